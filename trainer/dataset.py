"""Ground-truth dataset: worlds -> RGB-D -> RRT* shortest paths -> affinity-propagation exemplars -> shards.

One work unit is one world: its obstacles, ``pairs_per_world`` start/goal
pairs, each with a random full robot state (left arm, head pan, grippers;
``trainer.worlds.random_full_problems``, one state per ``pairs_per_state``
consecutive pairs) in which both are collision-free for the whole robot, an
RRT* path per pair (OMPL RRT* for ``rrtstar_time`` s, then shortcutting)
checked by ``CollisionChecker(robot, scene, state=...)``, the path's
waypoints clustered by affinity propagation (scikit-learn) into exemplars
kept in path order and fixed to K rows, and the RGB-D+ image of a frame
rendered with the whole robot at the start state from a random camera mount
(``trainer.render.random_mount``: the training pose half of the time),
re-projected into the canonical (training) camera by
``service.encoding.encode_frame``, the function the service calls. Each world becomes ``shard-NNNNN.npz``; existing
shards are skipped, so an interrupted run resumes where it stopped. A
``manifest.json`` records the seed, counts and a digest of the shards.

Arrays per shard (N = pairs kept):
  y0 (N, 5, 32, 32) float32, exemplars (N, K, 7) float32 in [0, 1],
  start, goal (N, 7) float64 rad, world (N,) int64, path_length (N,) float64,
  path_points (P, 7) + path_offsets (N + 1,) the ground-truth paths (rad),
  gt_connect (N,) True where RRT* found nothing and RRT-Connect + shortcutting stood in,
  left (N, 7) rad, head_pan (N,) rad, grippers (N, 2) m (right, left): the robot's other joints,
  state_group (N,) int64 world * 1000 + the state's number (pairs sharing one state),
  camera_kind (N,) int8 index into trainer.render.MOUNTS, camera_pose (N, 4, 4) the frame's camera.

Seeds: world ``i`` of seed ``s`` draws everything (world, states, pairs,
mounts, noise) from ``numpy.random.default_rng([s, i])``: a two-word stream,
never one of ``benchmarks.hard_worlds``' three-word ``[SEED_TAG, s, i]``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from service import encoding
from service.camera import DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE, Camera, realsense_d435
from service.collision import CollisionChecker
from service.planner import PlannerKind, PlanSettings, PlanningProblem, SamplerKind, plan
from service.robot import load_robot

FORMAT = 2


class DatasetConfigError(ValueError):
    """Bad dataset parameters."""


@dataclass(frozen=True)
class DatasetConfig:
    worlds: int = 100
    pairs_per_world: int = 50
    seed: int = 0
    rrtstar_time: float = 0.7  # seconds of RRT* per problem (the paper used 30 s)
    k: int = encoding.EXEMPLAR_ROWS
    waypoint_step: float = 0.1  # rad between the path samples given to affinity propagation
    render_width: int = 320  # the training camera's pose and field of view at this resolution
    render_height: int = 240
    workers: int = 2
    engine: str = "process"  # "process" (local pool) or "ray"
    pairs_per_state: int = 5  # consecutive pairs sharing one random full robot state
    random_mounts: bool = True  # False: every frame from the training camera (the paper's setting)
    blocked_share: float = 0.0  # share of pairs whose straight line must be blocked (0: as drawn, the paper's)

    def __post_init__(self) -> None:
        if self.worlds < 1 or self.pairs_per_world < 1:
            raise DatasetConfigError("worlds and pairs_per_world must be >= 1")
        if self.pairs_per_state < 1:
            raise DatasetConfigError("pairs_per_state must be >= 1")
        if not (0.01 <= self.rrtstar_time <= 120):
            raise DatasetConfigError("rrtstar_time must be within [0.01, 120] s")
        if self.engine not in ("process", "ray"):
            raise DatasetConfigError("engine must be 'process' or 'ray'")
        if self.workers < 1:
            raise DatasetConfigError("workers must be >= 1")
        if not (0.0 <= self.blocked_share <= 1.0):
            raise DatasetConfigError("blocked_share must be within [0, 1]")

    @property
    def camera(self):
        """The training camera at the render resolution."""
        return realsense_d435(self.render_width, self.render_height, DEFAULT_CAMERA.pose)

    @property
    def canonical_camera(self) -> Camera:
        """The camera every frame is re-projected into (the model card's ``camera``)."""
        return DEFAULT_CAMERA


def densify(path: np.ndarray, step: float) -> np.ndarray:
    """(M, 7) path -> waypoints every <= ``step`` rad along it (vertices kept), in order."""
    path = np.asarray(path, float)
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * (i / n) for i in range(1, n + 1))
    return np.asarray(out)


def affinity_exemplars(path: np.ndarray, joint_limits: np.ndarray, step: float, seed: int = 0) -> np.ndarray:
    """Affinity-propagation exemplars of a path's waypoints, in path order. Returns (n, 7) rad.

    Clustering runs on joint values scaled to [0, 1] by the limits (the matrix's
    space). Start and goal are always kept as the first and last exemplar.
    """
    from sklearn.cluster import AffinityPropagation
    from sklearn.exceptions import ConvergenceWarning
    import warnings

    way = densify(path, step)
    if len(way) <= 2:
        return way
    x = encoding.scale_joints(way, joint_limits)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ap = AffinityPropagation(random_state=seed, max_iter=400, convergence_iter=30).fit(x)
    idx = ap.cluster_centers_indices_
    if idx is None or len(idx) == 0:
        idx = np.array([len(way) // 2])
    idx = np.unique(np.concatenate([[0], np.sort(idx), [len(way) - 1]]))
    return way[idx]


def ground_truth(checker: CollisionChecker, start, goal, budget: float, rng: np.random.Generator):
    """Shortest path we can afford: OMPL RRT* (uniform) for ``budget`` s, then shortcutting.

    When RRT* finds nothing in its budget, RRT-Connect (same budget) plus
    shortcutting stands in, so hard problems are not silently dropped from the
    data; the shorter of the two is returned when both succeed.
    Returns (PlanResult, planner name).
    """
    problem = PlanningProblem(np.asarray(start), np.asarray(goal), checker)
    star = plan(problem, PlanSettings(planner=PlannerKind.RRTSTAR, sampler=SamplerKind.UNIFORM, time_limit=budget,
                                      simplify=True, time_parameterize=False), rng)
    if star.ok:
        return star, "rrtstar"
    connect = plan(problem, PlanSettings(planner=PlannerKind.RRTCONNECT, sampler=SamplerKind.UNIFORM,
                                         time_limit=budget, simplify=True, time_parameterize=False), rng)
    return connect, "rrtconnect"


def _world_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, index])


def build_world_shard(config: DatasetConfig, index: int, out_dir: str) -> dict:
    """Make (or skip, if present) the shard of world ``index``. Returns its summary."""
    from trainer.render import render_rgbd
    from trainer.worlds import random_world

    out = Path(out_dir)
    shard = out / f"shard-{index:05d}.npz"
    world_file = out / "worlds" / f"world-{index:05d}.json"
    if shard.exists() and world_file.exists():
        with np.load(shard) as d:
            return {"world": index, "pairs": int(len(d["start"])), "skipped": True}
    from trainer.render import MOUNTS, random_mount
    from trainer.worlds import random_full_problems

    t0 = time.perf_counter()
    robot = load_robot()
    rng = _world_rng(config.seed, index)
    world = random_world(rng, robot=robot)
    problems = random_full_problems(world, robot, rng, config.pairs_per_world, per_state=config.pairs_per_state,
                                    blocked_share=config.blocked_share)
    canonical = config.canonical_camera
    keys = ("y0", "exemplars", "start", "goal", "path_length", "gt_connect", "left", "head_pan", "grippers",
            "state_group", "camera_kind", "camera_pose")
    rows = {k: [] for k in keys}
    paths = []
    failed = 0
    groups: dict[int, int] = {}
    for problem, checker in problems:
        group = groups.setdefault(id(checker), len(groups))
        start, goal, state = problem.start, problem.goal, problem.state
        res, gt_planner = ground_truth(checker, start, goal, config.rrtstar_time, rng)
        if config.random_mounts:
            kind, camera = random_mount(rng, config.render_width, config.render_height)
        else:
            kind, camera = "training", config.camera
        if not res.ok:
            failed += 1
            continue
        ex = affinity_exemplars(res.path, robot.joint_limits, config.waypoint_step)
        frame = render_rgbd(world, robot, state, camera, rng)
        y0 = encoding.encode_frame(frame.rgb, frame.depth, camera, canonical, start, goal, robot.joint_limits,
                                   DEFAULT_DEPTH_RANGE)
        rows["y0"].append(y0)
        rows["exemplars"].append(encoding.exemplars_to_matrix(ex, config.k, robot.joint_limits))
        rows["start"].append(start)
        rows["goal"].append(goal)
        rows["path_length"].append(res.path_length)
        rows["gt_connect"].append(gt_planner == "rrtconnect")
        rows["left"].append(state.left)
        rows["head_pan"].append(state.head_pan)
        rows["grippers"].append((state.right_gripper, state.left_gripper))
        rows["state_group"].append(index * 1000 + group)
        rows["camera_kind"].append(MOUNTS.index(kind))
        rows["camera_pose"].append(camera.pose)
        paths.append(res.path)
    n = len(paths)
    arrays = {
        "y0": np.asarray(rows["y0"], np.float32).reshape(n, encoding.CHANNELS, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE),
        "exemplars": np.asarray(rows["exemplars"], np.float32).reshape(n, config.k, robot.dof),
        "start": np.asarray(rows["start"], float).reshape(n, robot.dof),
        "goal": np.asarray(rows["goal"], float).reshape(n, robot.dof),
        "world": np.full(n, index, np.int64),
        "path_length": np.asarray(rows["path_length"], float),
        "gt_connect": np.asarray(rows["gt_connect"], bool),
        "path_points": np.concatenate(paths) if paths else np.zeros((0, robot.dof)),
        "path_offsets": np.concatenate([[0], np.cumsum([len(p) for p in paths])]).astype(np.int64),
        "left": np.asarray(rows["left"], float).reshape(n, 7),
        "head_pan": np.asarray(rows["head_pan"], float).reshape(n),
        "grippers": np.asarray(rows["grippers"], float).reshape(n, 2),
        "state_group": np.asarray(rows["state_group"], np.int64).reshape(n),
        "camera_kind": np.asarray(rows["camera_kind"], np.int8).reshape(n),
        "camera_pose": np.asarray(rows["camera_pose"], float).reshape(n, 4, 4),
    }
    (out / "worlds").mkdir(parents=True, exist_ok=True)
    world_file.write_text(json.dumps(world.to_dict()))
    tmp = shard.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, shard)  # atomic: a killed run never leaves a half shard
    return {"world": index, "pairs": n, "failed": failed, "seconds": time.perf_counter() - t0, "skipped": False}


def shard_digest(out_dir: str | os.PathLike) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(out_dir).glob("shard-*.npz")):
        h.update(p.name.encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def write_manifest(config: DatasetConfig, out_dir: str | os.PathLike, summaries: list[dict]) -> dict:
    out = Path(out_dir)
    pairs = 0
    shards = sorted(out.glob("shard-*.npz"))
    for p in shards:
        with np.load(p) as d:
            pairs += int(len(d["start"]))
    manifest = {
        "format": FORMAT,
        "config": asdict(config),
        "worlds": len(shards),
        "pairs": pairs,
        "k": config.k,
        "digest": shard_digest(out),
        "camera": config.camera.to_dict(),
        "canonical_camera": config.canonical_camera.to_dict(),
        "encoding": {"function": "service.encoding.encode_frame", "reproject_factor": encoding.REPROJECT_FACTOR},
        "depth_range": list(DEFAULT_DEPTH_RANGE),
        "failed_ground_truth": int(sum(s.get("failed", 0) for s in summaries)),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def build_dataset(config: DatasetConfig, out_dir: str | os.PathLike, *, progress: bool = True,
                  world_indices: list[int] | None = None) -> dict:
    """Build all shards (resuming), on a local process pool or Ray, then write the manifest."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    indices = list(range(config.worlds)) if world_indices is None else list(world_indices)
    summaries: list[dict] = []
    bar = tqdm(total=len(indices), desc="worlds", unit="world", disable=not progress)
    if config.engine == "ray":
        import ray  # optional engine for clusters: pip install ray

        if not ray.is_initialized():
            ray.init(num_cpus=config.workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(build_world_shard)
        pending = [remote.remote(config, i, str(out)) for i in indices]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            summaries.append(ray.get(done[0]))
            bar.update(1)
    elif config.workers == 1:
        for i in indices:
            summaries.append(build_world_shard(config, i, str(out)))
            bar.update(1)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(config.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(build_world_shard, config, i, str(out)) for i in indices]
            for f in as_completed(futures):
                summaries.append(f.result())
                bar.set_postfix(pairs=sum(s["pairs"] for s in summaries))
                bar.update(1)
    bar.close()
    return write_manifest(config, out, summaries)


def load_world(out_dir: str | os.PathLike, index: int):
    from trainer.worlds import World

    return World.from_dict(json.loads((Path(out_dir) / "worlds" / f"world-{index:05d}.json").read_text()))


def ground_truth_paths(data: dict, i: int) -> np.ndarray:
    """The i-th ground-truth path (rad) of a loaded shard dict."""
    off = data["path_offsets"]
    return data["path_points"][off[i] : off[i + 1]]


def sample_state(data: dict, i: int):
    """The full robot state (service.robot.RobotState) of sample i of a loaded shard dict, at its start.

    Datasets of format 1 (no state arrays) give RobotState.default(start).
    """
    from service.robot import RobotState

    start = np.asarray(data["start"][i], float)
    if "left" not in data:
        return RobotState.default(start)
    g = data["grippers"][i]
    return RobotState(arm=start, left=np.asarray(data["left"][i], float), head_pan=float(data["head_pan"][i]),
                      right_gripper=float(g[0]), left_gripper=float(g[1]))
