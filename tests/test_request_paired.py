"""benchmarks.request_paired: two checkouts' requests in turns, each in its own worker process (real
pipelines, real ONNX Runtime, OMPL and the compiled checks)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import request_paired

ROOT = Path(__file__).resolve().parents[1]


def test_a_folder_that_is_no_checkout_is_one_line_and_exit_2(tmp_path, capsys):
    assert request_paired.main(["--quick", "--a", str(tmp_path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a checkout" in err[0]
    assert request_paired.main(["--quick", "--a", str(ROOT), "--time", "0", "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_this_checkout_against_itself_in_turns(tmp_path):
    assert request_paired.main(["--quick", "--a", str(ROOT), "--b", str(ROOT), "--frames", "2", "--out",
                                str(tmp_path)]) == 0
    results = json.loads((tmp_path / "request-paired-quick.json").read_text())["results"]
    assert len(results["runs"]["A"]) == len(results["runs"]["B"]) == 2
    for side in "AB":
        for run in results["runs"][side]:
            assert run["overhead"] > run["perception"] > 0 and run["planning"] > 0
    assert set(results["stages"]) == set(request_paired.STAGES)
    assert results["a"] == results["b"] and "/" not in results["a"]  # a commit, never a machine path
    assert str(ROOT) not in (tmp_path / "request-paired-quick.json").read_text()
    md = (tmp_path / "request-paired-quick.md").read_text()
    assert "| perception |" in md and "B / A paired p50" in md
