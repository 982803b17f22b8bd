"""What the deep fuzzing pass does to a generated ``POST /v1/plan`` JSON body (``deepen``).

It gets a real 640x480 frame (the installed camera's size) in place of its random images and at
most 0.1 s of planning time, so what was generated for the joints, names, camera, planner, sampler
and scaling factors reaches perception and the planner. Every other body also has its start and
goal replaced by states inside Baxter's limits (random floats almost never are), so the camera,
planner, sampler and scaling factors are exercised past the joint checks too. Deterministic: the
choice is a digest of the body.
"""

from __future__ import annotations

import functools
import hashlib
import json
from typing import Any


@functools.lru_cache(maxsize=1)
def _frame() -> dict:
    from tests.conftest import empty_frame, make_body

    body = make_body(*empty_frame())
    return {"rgb": body["rgb"], "depth": body["depth"]}


def deepen(body: Any) -> Any:
    if not (isinstance(body, dict) and "start_state" in body and "rgb" in body and "depth" in body):
        return body
    digest = hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).digest()[0]
    body = {**body, **_frame()}
    if digest % 2:
        from tests.conftest import GOAL, START

        body["start_state"] = {"position": list(START)}
        body["goal_state"] = {"position": list(GOAL)}
    t = body.get("allowed_planning_time")
    if isinstance(t, (int, float)) and not isinstance(t, bool):
        body["allowed_planning_time"] = min(0.1, t)
    return body
