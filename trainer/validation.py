"""Validation hooks for ``trainer.wgan.fit``: are generated exemplars collision-free on held-out scenes?

``collision_validate_fn`` builds the ``validate_fn`` that ``fit`` calls once per
epoch. It only needs, per validation world (or, with ``key="state_group"``,
per world and full robot state), an object with
``check(qs (M, 7) rad) -> (M,) bool`` (True = collision-free), such as
``service.collision.CollisionChecker`` built on the true scene meshes at the
robot's full state. The uniform-random baseline is computed once, so every
epoch's number can be read against it.
"""

from __future__ import annotations

from typing import Callable, Mapping, Protocol

import numpy as np

from service import encoding


class StateChecker(Protocol):
    def check(self, qs: np.ndarray) -> np.ndarray: ...


def collision_validate_fn(
    val_data: Mapping[str, np.ndarray],
    checkers: Mapping[int, StateChecker],
    joint_limits: np.ndarray,
    n: int = 4,
    max_samples: int = 256,
    seed: int = 0,
    key: str = "world",
) -> Callable[[Callable], dict[str, float]]:
    """validate_fn(gen_fn) -> {collision_free, collision_free_uniform}.

    val_data: the shard arrays of the validation split (``y0``, and ``key``);
    checkers: value of ``val_data[key]`` (a world index, or a state group) ->
    checker for that world's true scene (at that group's robot state); joint_limits
    (7, 2) rad. Each epoch: n proposals per sample (up to max_samples samples
    whose world has a checker), every row of every matrix checked;
    collision_free is the fraction of valid rows. collision_free_uniform is the
    same fraction for uniform random states (fixed across epochs).
    """
    worlds = np.asarray(val_data[key])
    keep = np.flatnonzero(np.isin(worlds, list(checkers)))
    if len(keep) == 0:
        raise ValueError("no validation sample has a checker for its world")
    keep = np.random.default_rng(seed).permutation(keep)[:max_samples]
    y0, w = np.asarray(val_data["y0"])[keep], worlds[keep]
    lim = np.asarray(joint_limits, dtype=np.float64)

    def fraction(states_by_world: dict[int, np.ndarray]) -> float:
        ok = total = 0
        for world, qs in states_by_world.items():
            valid = np.asarray(checkers[world].check(qs), dtype=bool)
            ok += int(valid.sum())
            total += len(valid)
        return ok / max(total, 1)

    rng = np.random.default_rng(seed + 1)
    uniform = {}
    for world in np.unique(w):
        m = int(np.sum(w == world)) * n * 4
        uniform[int(world)] = lim[:, 0] + rng.uniform(size=(m, encoding.N_JOINTS)) * (lim[:, 1] - lim[:, 0])
    baseline = fraction(uniform)

    def validate(gen_fn: Callable) -> dict[str, float]:
        mats = gen_fn(y0, n, np.random.default_rng(seed + 2))  # (B, n, K, 7)
        q = encoding.matrix_to_exemplars(mats, lim)
        by_world = {int(world): q[w == world].reshape(-1, encoding.N_JOINTS) for world in np.unique(w)}
        return {"collision_free": fraction(by_world), "collision_free_uniform": baseline}

    return validate
