"""Validation of a generator during ``trainer.wgan.fit``: distance to the truth, and collision-free exemplars.

``make_callable`` wraps a torch generator as the service calls its ONNX twin;
``validation_metrics`` is the mean distance of its matrices to the
ground-truth exemplars (and the straight line's, the baseline to beat).

``collision_validate_fn`` builds the ``validate_fn`` that ``fit`` calls once per
epoch. It only needs, per validation world (or, with ``key="state_group"``,
per world and full robot state), an object with
``check(qs (M, 7) rad) -> (M,) bool`` (True = collision-free), such as
``service.collision.CollisionChecker`` built on the true scene meshes at the
robot's full state. The uniform-random baseline is computed once, so every
epoch's number can be read against it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Mapping, Protocol

import numpy as np

from service import encoding

if TYPE_CHECKING:
    import torch

# generator_callable(y0 (B, 5, 32, 32), n, rng) -> (B, n, K, 7) matrices in [0, 1]
GeneratorCallable = Callable[[np.ndarray, int, np.random.Generator], np.ndarray]


def make_callable(generator: "torch.nn.Module", t: int, batch: int = 1024, clean_condition: bool = False) -> GeneratorCallable:
    """Wrap a torch generator like the service does: (y0 (B,5,32,32), n, rng) -> (B, n, K, 7) in [0, 1]."""
    import torch

    b = float(encoding.beta_hat(t))

    def call(y0: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        y0 = np.asarray(y0, dtype=np.float32)
        big = np.repeat(y0, n, axis=0)
        eps = rng.standard_normal(big.shape, dtype=np.float32)
        y_t = encoding.diffuse(big, b, eps, clean_condition=clean_condition)
        was_training = generator.training
        generator.eval()
        with torch.no_grad():
            out = torch.cat([generator(torch.from_numpy(y_t[i:i + batch])) for i in range(0, len(y_t), batch)])
        generator.train(was_training)
        out = np.clip(out.numpy(), 0.0, 1.0)
        return out.reshape(y0.shape[0], n, *out.shape[1:])

    return call


def matrix_distance(generated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean over the K rows of the L2 distance in scaled joint space.

    generated: (..., n, K, 7); truth: (..., K, 7). Returns (..., n).
    """
    return np.linalg.norm(generated - truth[..., None, :, :], axis=-1).mean(axis=-1)


def validation_metrics(gen_fn: GeneratorCallable, val_data: dict[str, np.ndarray], n: int,
                       rng: np.random.Generator, max_samples: int | None = None) -> dict[str, float]:
    """val_l2: mean matrix distance over samples and n proposals; val_best_of_n_l2: mean of the best proposal;
    val_l2_straight_line: the exact start -> goal line's distance (no diffusion noise on start and goal)."""
    y0, truth = val_data["y0"], val_data["exemplars"]
    if max_samples is not None and len(y0) > max_samples:
        idx = np.random.default_rng(0).choice(len(y0), max_samples, replace=False)
        y0, truth = y0[idx], truth[idx]
    dist = matrix_distance(gen_fn(y0, n, rng), truth)
    # the exact straight line start -> goal (read from the clean condition cells): the baseline to beat
    cond = np.asarray(y0)[:, 4].reshape(len(y0), -1)[:, : encoding.CONDITION_LENGTH]
    s = np.linspace(0.0, 1.0, truth.shape[1])[None, :, None]
    line = (1.0 - s) * cond[:, None, : encoding.N_JOINTS] + s * cond[:, None, encoding.N_JOINTS:]
    return {"val_l2": float(dist.mean()), "val_best_of_n_l2": float(dist.min(axis=1).mean()),
            "val_l2_straight_line": float(matrix_distance(line[:, None], truth).mean())}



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
