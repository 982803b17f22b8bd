"""Exemplars moved out of collision before Algorithm 1 uses them.

The generator's exemplars are centres, not states: on unseen frames ~12% of them lie
in collision in the perceived occupancy (Table I, "exemplars free in truth"), and
Algorithm 1's sigma_0 level draws those exact copies only to reject them, while the
learned RRT-Connect's exemplar chain has to skip them. An invalid row is replaced by
the valid draw nearest to it among a few Gaussian draws around it, at growing sigmas
(the same kind of draw Algorithm 1 makes); a row with no valid draw near it stays as
the generator gave it. Rows keep their place, so the exemplars' path order holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class RepairStats:
    """rows: exemplar rows looked at; invalid: rows in collision; repaired: invalid rows replaced."""

    rows: int = 0
    invalid: int = 0
    repaired: int = 0


def repair_exemplars(exemplars: np.ndarray, check_many: Callable[[np.ndarray], np.ndarray],
                     joint_limits: np.ndarray, rng: np.random.Generator,
                     sigmas: tuple[float, ...] = (0.02, 0.05, 0.1), draws: int = 8
                     ) -> tuple[np.ndarray, RepairStats]:
    """exemplars (..., K, dof) rad -> (the same shape, stats).

    ``check_many(qs (N, dof)) -> (N,) bool`` (True = valid) is the planner's checker. Each row in collision
    gets ``draws`` draws from N(row, sigma^2 I) (clipped to ``joint_limits`` (dof, 2)) per sigma, smallest
    sigma first, and becomes the valid draw nearest to it; all draws of one sigma are checked in one call.
    Every random draw comes from ``rng`` and only rows in collision draw. No sigmas: nothing changes.
    """
    ex = np.array(exemplars, dtype=np.float64)  # a copy: the caller's array is left as it was
    if ex.ndim < 2 or ex.shape[-1] != len(joint_limits):
        raise ValueError(f"exemplars must be (..., K, {len(joint_limits)}), got {ex.shape}")
    flat = ex.reshape(-1, ex.shape[-1])
    if not len(flat) or not sigmas:
        return ex, RepairStats(rows=len(flat))
    lim = np.asarray(joint_limits, float)
    todo = np.flatnonzero(~np.asarray(check_many(flat), bool))
    invalid = len(todo)
    for sigma in sigmas:
        if not len(todo):
            break
        centres = flat[todo]
        qs = centres[:, None, :] + rng.normal(0.0, sigma, size=(len(todo), draws, flat.shape[1]))
        qs = np.clip(qs, lim[:, 0], lim[:, 1])
        valid = np.asarray(check_many(qs.reshape(-1, flat.shape[1])), bool).reshape(len(todo), draws)
        dist = np.where(valid, np.linalg.norm(qs - centres[:, None, :], axis=2), np.inf)
        pick = np.argmin(dist, axis=1)
        found = valid.any(axis=1)
        flat[todo[found]] = qs[found, pick[found]]
        todo = todo[~found]
    return flat.reshape(ex.shape), RepairStats(rows=len(flat), invalid=invalid, repaired=invalid - len(todo))
