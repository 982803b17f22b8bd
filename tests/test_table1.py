"""benchmarks.table1: the statistics by hand, and the quick variant end to end (real server, OMPL, FCL, truth)."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.table1 import Outcome, aggregate, mean_std, wilson

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        # Wilson (1927) score interval, z = 1.96: the two roots p of (p - k/n)^2 = z^2 p (1 - p) / n,
        # solved as a quadratic in p (not the centre +- half form the code uses)
        (5, 10, 0.2366, 0.7634),
        (0, 10, 0.0, 0.2775),
        (10, 10, 0.7225, 1.0),
        (63, 100, 0.5322, 0.7182),
        (1, 2, 0.0945, 0.9055),
    ],
)
def test_wilson_interval_matches_hand_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)


def test_wilson_without_requests_is_the_whole_interval():
    assert wilson(0, 0) == (0.0, 1.0)


def test_mean_std_is_the_sample_std():
    m, s, n = mean_std([1.0, 2.0, 4.0, None])
    assert n == 3 and m == pytest.approx(7 / 3)
    assert s == pytest.approx(math.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) / 2))
    assert mean_std([3.0])[:2] == (3.0, 0.0)
    assert all(math.isnan(x) for x in mean_std([])[:2])


def _row(problem, config, outcome, length=None, time=None, **kw):
    return dict(problem=problem, config=config, outcome=outcome.value, code=kw.pop("code", "SUCCESS"),
                path_length=length, planning_time=time, camera="training", **kw)


def test_aggregate_counts_what_the_truth_said():
    ok, bad, other = Outcome.TRUE_SUCCESS, Outcome.CLAIMED_COLLIDING, Outcome.OTHER
    rows = [
        _row(0, "peer/uniform/0.1", ok, 4.0, 0.05),
        _row(1, "peer/uniform/0.1", ok, 2.0, 0.07),
        _row(2, "peer/uniform/0.1", other, code="TIMED_OUT"),
        # ours: problem 0 shorter than the peer, 1 colliding, 2 solved (the peer did not), 3 refused
        _row(0, "rrt/learned/0.1", ok, 3.0, 0.02, exemplars=10, exemplars_free=9, fell_back=False,
             straight_length=2.5),
        _row(1, "rrt/learned/0.1", bad, 1.0, 0.03, exemplars=10, exemplars_free=4, fell_back=True),
        _row(2, "rrt/learned/0.1", ok, 5.0, 0.06, exemplars=10, exemplars_free=10, fell_back=False),
        _row(3, "rrt/learned/0.1", Outcome.FALSE_REFUSAL, code="GOAL_IN_COLLISION"),
        _row(0, "rrt/learned/0.5", other, code="TIMED_OUT"),  # another budget: not mixed in
    ]
    cells = {(c.config, c.budget): c for c in aggregate(rows, ["peer/uniform", "rrt/learned"], [0.1, 0.5])}
    c = cells[("rrt/learned", 0.1)]
    assert (c.requests, c.true_success, c.claimed_colliding, c.refusals, c.false_refusals) == (4, 2, 1, 1, 1)
    assert c.success_ci == wilson(2, 4)
    assert c.time_mean == pytest.approx(0.04) and c.length_mean == pytest.approx(4.0)
    assert c.length_std == pytest.approx(math.sqrt(2.0))  # lengths 3 and 5, true successes only
    assert (c.exemplars, c.exemplars_free) == (30, 23) and c.exemplar_validity == pytest.approx(23 / 30)
    assert c.learned_answers == 3 and c.fallback_rate == pytest.approx(1 / 3)
    assert c.paired == 1 and c.length_vs_peer == pytest.approx(3.0 / 4.0)  # only problem 0 is solved by both
    assert c.length_floor == pytest.approx(2.5 / 4.0)  # the straight line over the peer's length, same problems
    p = cells[("peer/uniform", 0.1)]
    assert math.isnan(cells[("rrt/learned", 0.5)].length_floor)  # nothing paired there
    assert p.requests == 3 and p.true_success == 2 and p.other == {"TIMED_OUT": 1}
    assert math.isnan(p.exemplar_validity) and p.learned_answers == 0
    assert cells[("rrt/learned", 0.5)].requests == 1 and cells[("rrt/learned", 0.5)].true_success == 0
    assert cells[("peer/uniform", 0.5)].requests == 0 and math.isnan(cells[("peer/uniform", 0.5)].success_rate)


@pytest.mark.slow
def test_quick_table1_end_to_end(tmp_path):
    """One held-out problem through a real local server: every row at both quick budgets, judged by the truth,
    exemplars from the wire judged too, and the JSON / CSV / Markdown / PNG written."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.table1", "--quick", "--problems", "1", "--workers", "1",
                           "--gt-time", "0.5", "--out", str(tmp_path), "--no-progress"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((tmp_path / "table1-quick.json").read_text())
    res = doc["results"]
    configs = ["peer/uniform", "rrt/uniform", "rrtstar/uniform", "rrt/learned", "rrtconnect/uniform",
               "rrtconnect/learned", "rrtconnect-x8/learned", "rrt/oracle", "rrtconnect/oracle"]
    assert res["configs"] == configs and res["budgets"] == [0.1, 0.5]
    skipped = len(res["skipped"])
    assert res["problems"] + skipped == 1
    if skipped:
        pytest.fail(f"problem 0 of seed 0 could not be built: {res['skipped']}")
    cells = res["cells"]
    assert len(cells) == len(configs) * 2 and all(c["requests"] == 1 for c in cells)
    assert sum(c["claimed_colliding"] for c in cells) == 0  # the truth saw no colliding SUCCESS
    rows = res["rows"]
    learned = [r for r in rows if r["config"].split("/")[1] == "learned"]
    assert len(learned) == 6
    for r in learned:  # what the server generated came back on the wire and was judged
        if r["code"] in ("SUCCESS", "TIMED_OUT", "PLANNING_FAILED"):
            assert r["exemplars"] > 0 and 0 <= r["exemplars_free"] <= r["exemplars"]
            # and the rows Algorithm 1 used (the generated ones, those in collision repaired)
            assert r["sampled_exemplars"] > 0 and 0 <= r["sampled_exemplars_free"] <= r["sampled_exemplars"]
            assert isinstance(r["fell_back"], bool)
    with open(tmp_path / "table1-quick.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(cells) and {t["config"] for t in table} == set(configs)
    md = (tmp_path / "table1-quick.md").read_text()
    assert "RRT-WGAN" in md and "63%" in md  # the paper's column beside ours
    png = (tmp_path / "table1-quick.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_must_show_checks_and_their_edge_cases():
    from benchmarks.table1 import must_show

    ok, other = Outcome.TRUE_SUCCESS, Outcome.OTHER
    rows = []
    for p in range(4):  # peer solves all 4 with length 4; RRT + learned solves 3 with length 3 (0.75x)
        rows.append(_row(p, "peer/uniform/0.1", ok, 4.0, 0.05))
        rows.append(_row(p, "rrt/learned/0.1", ok if p < 3 else other, 3.0, 0.05, exemplars=10, exemplars_free=9,
                         fell_back=False))
        rows.append(_row(p, "rrt/uniform/0.1", ok if p == 0 else other, 5.0, 0.05))
    configs = ["peer/uniform", "rrt/uniform", "rrt/learned"]
    cells = aggregate(rows, configs, [0.1])
    ms = must_show(cells, [c.as_dict() for c in cells])
    r = ms["rrt_learned_over_uniform_other_cameras"]
    assert (r["learned"], r["uniform"], r["ratio"], r["passed"]) == (3, 1, 3.0, True)
    v = ms["best_learned_vs_peer"]["0.1"]
    assert v["best"] == "rrt/learned" and v["length_vs_peer"] == pytest.approx(0.75)
    assert not v["passed"]  # 3 < the peer's 4 successes, however short the paths
    assert ms["exemplars_free_in_truth"]["share"] == pytest.approx(0.9) and ms["exemplars_free_in_truth"]["passed"]
    assert ms["claimed_colliding_service"] == {"count": 0, "passed": True}
    # nothing solved by either: no ratio, not a pass
    none = [dict(r, outcome=other.value, code="TIMED_OUT") for r in rows]
    cells = aggregate(none, configs, [0.1])
    r = must_show(cells, [c.as_dict() for c in cells])["rrt_learned_over_uniform_other_cameras"]
    assert math.isnan(r["ratio"]) and r["passed"] is False


def test_paired_counts_each_problem_once():
    from benchmarks.table1 import paired

    ok, other = Outcome.TRUE_SUCCESS, Outcome.OTHER
    rows = [_row(0, "a/x/0.1", ok, 2.0), _row(0, "b/y/0.1", ok, 4.0),  # both, a half as long
            _row(1, "a/x/0.1", ok, 1.0), _row(1, "b/y/0.1", other),
            _row(2, "a/x/0.1", other), _row(2, "b/y/0.1", ok, 1.0),
            _row(3, "a/x/0.1", other), _row(3, "b/y/0.1", other),
            _row(4, "a/x/0.1", ok, 1.0)]  # b never asked about problem 4: not paired
    p = paired(rows, "a/x", "b/y", 0.1)
    assert (p["problems"], p["both"], p["only_a"], p["only_b"], p["neither"]) == (4, 1, 1, 1, 1)
    assert p["length_ratio"] == pytest.approx(0.5)


def test_plot_and_csv_take_all_or_nothing_rows(tmp_path):
    """k = n and k = 0 put a Wilson bound on the rate itself (up to rounding): the plot must still draw."""
    from benchmarks.table1 import write_csv, write_plot

    ok = Outcome.TRUE_SUCCESS
    rows = [_row(p, "rrt/learned/0.1", ok, 3.0, 0.05) for p in range(3)]
    rows += [_row(p, "rrt/uniform/0.1", Outcome.OTHER, code="TIMED_OUT") for p in range(3)]
    cells = aggregate(rows, ["rrt/learned", "rrt/uniform"], [0.1])
    results = {"configs": ["rrt/learned", "rrt/uniform"], "budgets": [0.1], "problems": 3, "model": "test",
               "cells": [c.as_dict() for c in cells]}
    png = write_plot(results, tmp_path / "t.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    with open(write_csv(results, tmp_path / "t.csv")) as f:
        table = list(csv.DictReader(f))
    assert [t["true_success"] for t in table] == ["3", "0"] and float(table[0]["success_ci_hi"]) == 1.0


def test_configs_pick_rows_in_their_full_run_order_and_refuse_unknown_ones():
    from benchmarks._common import UsageError
    from benchmarks.table1 import SERVICE_CONFIGS, _service_configs, config_name

    assert _service_configs(None) == SERVICE_CONFIGS
    picked = _service_configs("rrtconnect-x8/learned, rrt/learned")
    assert [config_name(*c) for c in picked] == ["rrt/learned", "rrtconnect-x8/learned"]  # SERVICE_CONFIGS order
    assert [SERVICE_CONFIGS.index(c) for c in picked] == [2, 5]  # the places their seeds are drawn from
    for bad in ("rrt/bogus", " , ", "rrt"):
        with pytest.raises(UsageError, match="choose from rrt/uniform"):
            _service_configs(bad)


def test_merge_joins_shards_and_a_later_run_replaces_its_rows():
    from benchmarks.table1 import merge_rows

    full = [{"problem": 0, "config": "rrt/learned/0.1", "v": "old"}, {"problem": 0, "config": "rrt/uniform/0.1", "v": "old"},
            {"problem": 1, "config": "rrt/learned/0.1", "v": "old"}]
    shard = [{"problem": 2, "config": "rrt/learned/0.1", "v": "shard"}]
    rerun = [{"problem": 0, "config": "rrt/learned/0.1", "v": "new"}]
    rows = merge_rows([full, shard, rerun])
    assert len(rows) == 4
    got = {(r["problem"], r["config"]): r["v"] for r in rows}
    assert got == {(0, "rrt/learned/0.1"): "new", (0, "rrt/uniform/0.1"): "old", (1, "rrt/learned/0.1"): "old",
                   (2, "rrt/learned/0.1"): "shard"}
