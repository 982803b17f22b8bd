"""A short certified motion off a start state that touches perceived voxels (MoveIt's "fix start state").

The start is where the robot is, so a start in contact with the occupancy is a perception
artefact (a table's 1 cm cells and its noise band under a gripper that hangs 1-2 cm above
the real table), not a collision; refusing it refuses a feasible request. MoveIt's
``FixStartStateCollision`` adapter jiggles such a start and plans from the first valid
state it finds, leaving the step to it unchecked. Here the step is checked: a state
``away`` near the start is taken only when

* ``away`` is valid against the whole occupancy (nothing perceived touches it), and
* the straight segment start -> away is certified (``CollisionChecker.path_certified``)
  against the occupancy less the voxels the start itself touches (``release``), and against
  the robot's own bodies: the step may pass through what the robot already fills at the
  start, through nothing else;
* no point of the arm can move more than ``max_sweep`` metres along it (the bound of ``sweep_radii``,
  which a real motion stays well inside), and the shortest such step is tried first.

Why the step cannot dip into a real obstacle next to the start: what is real lies inside occupied
voxels; the step may cross only voxels the start touches, and it must end clear of all of them, so
near a surface (a table's layer of voxels) it leaves the layer upwards or sideways through voxels
the start touches, never down through the voxels below them, which stay occupied.

Contacts with the robot's own bodies are never escaped: they are the model's geometry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .collision import CollisionChecker


@dataclass(frozen=True)
class EscapeSettings:
    """sigmas (rad): Gaussian draws around the start, smallest first, ``draws`` per sigma; the nearest valid
    draws (at most ``tries`` per sigma) are certified in turn. max_sweep (m): the farthest any arm point may
    move on the step."""

    # a start wedged between a table and a person has ~1 valid state in 256 draws near it (held-out problem
    # 247); 256 draws of each sigma are ~10 ms of checks, spent only for starts that touch voxels
    sigmas: tuple[float, ...] = (0.005, 0.01, 0.02, 0.03)
    draws: int = 256
    tries: int = 6
    max_sweep: float = 0.06
    resolution: float = 0.002


def escape_start(start: np.ndarray, checker: CollisionChecker, release: CollisionChecker,
                 rng: np.random.Generator, settings: EscapeSettings = EscapeSettings(),
                 deadline: float | None = None) -> np.ndarray | None:
    """start (7,) rad, in collision in ``checker`` -> a state (7,) near it reached by a certified step, or None.

    ``release``: a checker of the same robot state and the same scene less the voxels the start touches
    (``perception.release_start``). None when the start collides in ``release`` too (the robot's own bodies,
    or voxels beyond the start's), when no draw qualifies, or when ``deadline`` (time.perf_counter) passes.
    """
    start = np.asarray(start, float)
    if not release.is_valid(start):
        return None
    lim = checker.robot.joint_limits
    sweep = checker.sweep_radii()  # (NB, 7) metres per radian of each joint
    for sigma in settings.sigmas:
        if deadline is not None and time.perf_counter() > deadline:
            return None
        qs = np.clip(start + rng.normal(0.0, sigma, size=(settings.draws, len(start))), lim[:, 0], lim[:, 1])
        moved = (np.abs(qs - start) @ sweep.T).max(axis=1)
        short = moved <= settings.max_sweep
        qs, moved = qs[short], moved[short]
        if not len(qs):
            continue
        valid = checker.check(qs)
        qs, moved = qs[valid], moved[valid]
        for q in qs[np.argsort(moved)][: settings.tries]:
            if release.path_certified(np.stack([start, q]), settings.resolution, deadline) is True:
                return q
    return None
