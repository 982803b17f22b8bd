"""The dataset on disk: shards of training samples (written by ``trainer/dataset.py``, read by ``fit``).

A dataset is a folder with ``manifest.json`` and ``shard-00000.npz``... each
holding ``y0`` (N, 5, 32, 32) float32, ``exemplars`` (N, K, 7) float32 in
[0, 1], ``start``/``goal`` (N, 7) float64 rad, ``world`` (N,) int64,
``path_length`` (N,) float64 (:data:`DATA_KEYS`; :data:`OPTIONAL_KEYS` too
when every shard has them). Splits are by world, so no validation scene is
seen in training.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Final

import numpy as np

from service import encoding

DATA_KEYS: Final = ("y0", "exemplars", "start", "goal", "world", "path_length")
# Loaded too when every shard has them (dataset format 2: the robot's full state and the frame's camera).
OPTIONAL_KEYS: Final = ("left", "head_pan", "grippers", "state_group", "camera_kind", "camera_pose", "gt_connect")


class DatasetError(ValueError):
    """A dataset folder or array dict does not follow the shard contract."""


def read_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """The dataset's ``manifest.json`` (seed, counts, digest, ...)."""
    p = Path(folder) / "manifest.json"
    if not p.is_file():
        raise DatasetError(f"no manifest.json in {Path(folder).name}")
    return json.loads(p.read_text())


def check_data(data: dict[str, np.ndarray]) -> int:
    """Validate an array dict against the shard contract; returns the sample count."""
    missing = [k for k in DATA_KEYS if k not in data]
    if missing:
        raise DatasetError(f"dataset lacks arrays {missing}")
    n = len(data["y0"])
    shapes = {
        "y0": (n, encoding.CHANNELS, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE),
        "start": (n, encoding.N_JOINTS),
        "goal": (n, encoding.N_JOINTS),
        "world": (n,),
        "path_length": (n,),
    }
    for key, shape in shapes.items():
        if data[key].shape != shape:
            raise DatasetError(f"{key} has shape {data[key].shape}, expected {shape}")
    ex = data["exemplars"]
    if ex.ndim != 3 or ex.shape[0] != n or ex.shape[2] != encoding.N_JOINTS:
        raise DatasetError(f"exemplars has shape {ex.shape}, expected ({n}, K, 7)")
    return n


def load_shards(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """All ``shard-*.npz`` of a dataset folder, concatenated in shard order.

    Returns {y0 (N,5,32,32) f32, exemplars (N,K,7) f32, start/goal (N,7) f64 rad,
    world (N,) i64, path_length (N,) f64}, plus the OPTIONAL_KEYS every shard holds.
    """
    folder = Path(folder)
    shards = sorted(folder.glob("shard-*.npz"))
    if not shards:
        raise DatasetError(f"no shard-*.npz in {folder.name}")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in DATA_KEYS + OPTIONAL_KEYS}
    for s in shards:
        with np.load(s) as z:
            for k in DATA_KEYS:
                if k not in z:
                    raise DatasetError(f"{s.name} lacks {k!r}")
                parts[k].append(z[k])
            for k in OPTIONAL_KEYS:
                if k in z:
                    parts[k].append(z[k])
    dtypes = {"y0": np.float32, "exemplars": np.float32, "start": np.float64, "goal": np.float64,
              "world": np.int64, "path_length": np.float64}
    data = {k: np.concatenate(v).astype(dtypes.get(k, v[0].dtype), copy=False) for k, v in parts.items()
            if len(v) == len(shards)}
    check_data(data)
    return data


def dataset_digest(folder: str | os.PathLike) -> str:
    """The manifest's digest if it has one, else sha256 over the shard files (sorted)."""
    folder = Path(folder)
    try:
        d = read_manifest(folder).get("digest")
        if d:
            return str(d)
    except DatasetError:
        pass
    h = hashlib.sha256()
    for s in sorted(folder.glob("shard-*.npz")):
        h.update(s.name.encode())
        h.update(s.read_bytes())
    return "sha256:" + h.hexdigest()


def subset(data: dict[str, np.ndarray], index: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[index] for k, v in data.items()}


def split_by_world(
    data: dict[str, np.ndarray], val_fraction: float = 0.1, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Hold out whole workspaces: (train, val), no world appears in both.

    At least one world goes to validation (and one stays for training).
    """
    check_data(data)
    worlds = np.unique(data["world"])
    if len(worlds) < 2:
        raise DatasetError("need at least two worlds to hold some out")
    rng = np.random.default_rng(seed)
    n_val = int(np.clip(round(val_fraction * len(worlds)), 1, len(worlds) - 1))
    val_worlds = rng.choice(worlds, size=n_val, replace=False)
    is_val = np.isin(data["world"], val_worlds)
    return subset(data, np.flatnonzero(~is_val)), subset(data, np.flatnonzero(is_val))


def synthetic_data(n_worlds: int = 4, per_world: int = 8, k: int = encoding.EXEMPLAR_ROWS, seed: int = 0,
                   joint_limits: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A tiny learnable fake dataset in the shard format (for tests and smoke runs).

    Each world is a random image with a 'blob' whose position bends the path;
    the ground-truth matrix is the start->goal line plus that bend.
    """
    rng = np.random.default_rng(seed)
    lim = np.tile([[-1.0, 1.0]], (encoding.N_JOINTS, 1)) if joint_limits is None else np.asarray(joint_limits)
    n = n_worlds * per_world
    y0 = np.empty((n, encoding.CHANNELS, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE), np.float32)
    ex = np.empty((n, k, encoding.N_JOINTS), np.float32)
    start = np.empty((n, encoding.N_JOINTS))
    goal = np.empty((n, encoding.N_JOINTS))
    world = np.repeat(np.arange(n_worlds, dtype=np.int64), per_world)
    s = np.linspace(0.0, 1.0, k)[:, None]
    for w in range(n_worlds):
        img = rng.uniform(0.2, 0.4, (4, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE))
        cx, cy = rng.integers(4, 28, 2)
        img[:, cy - 3:cy + 3, cx - 3:cx + 3] = 0.9
        bend = (np.array([cx, cy, cx, cy, cx, cy, cx]) / 32.0 - 0.5) * 0.4
        for j in range(per_world):
            i = w * per_world + j
            u0, u1 = rng.uniform(0.2, 0.8, (2, encoding.N_JOINTS))
            start[i] = encoding.unscale_joints(u0, lim)
            goal[i] = encoding.unscale_joints(u1, lim)
            y0[i, :4] = img
            y0[i, 4] = encoding.condition_channel(start[i], goal[i], lim)
            m = (1 - s) * u0 + s * u1 + np.sin(np.pi * s) * bend
            ex[i] = np.clip(m, 0.0, 1.0)
    path_length = np.linalg.norm(goal - start, axis=1)
    return {"y0": y0, "exemplars": ex, "start": start, "goal": goal, "world": world, "path_length": path_length}


def write_shards(data: dict[str, np.ndarray], folder: str | os.PathLike, shard_size: int = 1024,
                 manifest: dict[str, Any] | None = None) -> Path:
    """Write an array dict in the shard format (used for tests; trainer/dataset.py writes real ones)."""
    n = check_data(data)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, lo in enumerate(range(0, n, shard_size)):
        np.savez(folder / f"shard-{i:05d}.npz", **{k: v[lo:lo + shard_size] for k, v in data.items()})
    (folder / "manifest.json").write_text(json.dumps({"count": n, **(manifest or {})}, indent=2))
    return folder
