"""benchmarks.exemplars: generated exemplars judged by the truth on held-out hard problems, per model."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.exemplars import summarise

ROOT = Path(__file__).resolve().parents[1]


def test_summarise_counts_rows_per_model_kind_and_camera():
    results = [
        {"index": 0, "kind": "near_person", "camera": "training", "counts": [(64, 32), (64, 60)]},
        {"index": 1, "kind": "hidden_box", "camera": "training", "counts": [(64, 64), (60, 0)]},
        {"index": 2, "skipped": "no free start state"},
    ]
    a, b = summarise(results, ["a", "b"])
    assert a["model"] == "a" and b["model"] == "b"
    assert a["groups"]["all"]["rows"] == 128 and a["groups"]["all"]["free"] == 96
    assert a["groups"]["all"]["share"] == pytest.approx(0.75)
    assert b["groups"]["all"]["rows"] == 124 and b["groups"]["all"]["free"] == 60
    assert b["groups"]["kind:hidden_box"] == {"rows": 60, "free": 0, "share": 0.0, "ci": b["groups"]["kind:hidden_box"]["ci"]}
    assert a["groups"]["camera:training"]["rows"] == 128
    lo, hi = a["groups"]["kind:near_person"]["ci"]
    assert lo < 0.5 < hi  # 32 of 64: the interval holds the share
    assert set(a["groups"]) == {"all", "kind:near_person", "kind:hidden_box", "camera:training"}


@pytest.mark.slow
def test_quick_run_judges_the_shipped_models_rows(tmp_path):
    """One held-out problem through the service's pipeline in process: the generated rows are judged by the truth,
    once per model given (the same model twice must give the same counts: the request's seed fixes the noise)."""
    model = ROOT / "service" / "models" / "ganplan.onnx"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.exemplars", "--quick", "--problems", "1", "--models",
                           str(model), str(model), "--names", "one", "two", "--line", "--out", str(tmp_path), "--no-progress"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "exemplars-quick.json").read_text())["results"]
    assert res["problems"] == 1 and not res["skipped"]
    one, two, line = (m["groups"]["all"] for m in res["models"])
    assert [m["model"] for m in res["models"]] == ["one", "two", "straight line"]
    assert one["rows"] > 0 and 0 <= one["free"] <= one["rows"]
    assert (one["rows"], one["free"]) == (two["rows"], two["free"])
    from service import encoding

    assert line["rows"] == encoding.EXEMPLAR_ROWS and 2 <= line["free"] <= line["rows"]  # start and goal are free
    assert "| all |" in (tmp_path / "exemplars-quick.md").read_text()
    png = (tmp_path / "exemplars-quick.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000


def test_bad_options_are_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    for args, needle in ((["--models", str(tmp_path / "none.onnx")], "no model file"),
                         (["--problems", "0"], "--problems"),
                         (["--names", "a", "b"], "one label per model")):
        proc = subprocess.run([sys.executable, "-m", "benchmarks.exemplars", *args, "--out", str(tmp_path)],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.count("\n") == 1 and needle in proc.stderr
