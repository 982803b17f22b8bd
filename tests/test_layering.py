"""The dependency direction: ``trainer`` and ``benchmarks`` import ``service``, never the reverse.

Two checks: every module of the ``service`` package imports in a fresh interpreter where
``trainer`` and ``benchmarks`` cannot be imported at all (a meta-path finder refuses them), and
no line of ``service/`` imports them, at module level or inside a function (read from the
source, so imports that only run when a function is called are seen too).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("trainer", "benchmarks")

_IMPORT_ALL = r"""
import importlib, importlib.abc, pkgutil, sys

class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {forbidden!r}:
            raise ImportError(f"{{name}} is not importable here")
        return None

sys.meta_path.insert(0, Refuse())
import service
failed, done = [], []
for info in pkgutil.walk_packages(service.__path__, "service."):
    try:
        importlib.import_module(info.name)
        done.append(info.name)
    except Exception as exc:
        failed.append(f"{{info.name}}: {{type(exc).__name__}}: {{exc}}")
print(len(done))
print("\n".join(failed))
"""


def test_every_service_module_imports_without_trainer_and_benchmarks():
    code = _IMPORT_ALL.format(forbidden=set(FORBIDDEN))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.strip().splitlines()
    imported, failures = int(lines[0]), [ln for ln in lines[1:] if ln.strip()]
    assert failures == [], failures
    expected = {p for p in (ROOT / "service").rglob("*.py") if "robots" not in p.parts}
    assert imported == len(expected) - 1, (imported, len(expected))  # every module but service/__init__.py itself


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import statement and importlib.import_module("literal") call in a file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in
              ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return found


def test_no_service_source_imports_trainer_or_benchmarks():
    offenders = []
    for path in sorted((ROOT / "service").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        offenders += [f"{rel}:{line} imports {mod}" for line, mod in _imports(path) if mod.split(".")[0] in FORBIDDEN]
    assert offenders == [], offenders


def test_the_source_scan_sees_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef g():\n    from trainer.worlds import World\n    import benchmarks.truth\n"
                 "    importlib.import_module('benchmarks.run')\n")
    assert [m for _, m in _imports(f)] == ["os", "trainer.worlds", "benchmarks.truth", "benchmarks.run"]
