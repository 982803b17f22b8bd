"""State and motion checks per second: exact FCL vs the fast path, against Baxter's full collision meshes, one core.

Scenes: ``none`` (the arm vs itself and the fixed bodies only), ``world`` (a
person, a table and a box from ``trainer.worlds`` plus the floor: analytic
primitives, the ground-truth case) and ``perceived`` (the occupancy that
perception makes of ``examples/sample_frame.npz``: voxels plus the floor, the
service's case) and ``hard`` (the service's occupancy of held-out hard problems of
``benchmarks.hard_worlds``, unseen scenes and cameras, the robot at each problem's
full state: one row per problem).

State sets: ``uniform`` (uniform in the joint limits) and ``planner`` (the
states RRT-Connect actually checks while planning in that scene: tree
extensions and motion checks, so mostly near obstacles and the robot; for
``hard`` between the problem's own start and goal).

For each: exact FCL states/s (``CollisionChecker(fast=False)``), the fast path
with its flagged self and other-body pairs sent to FCL (``compiled_pairs="none"``,
the previous design), the fast path as shipped in batches of 256 and one state
per call (what OMPL's validity checker does), the fraction of states that still
reach FCL, and how many verdicts differ from exact FCL (must be 0). Then, per
self / other-body pair, what the compiled triangle test and FCL cost per
flagged state (the measurement behind ``COMPILED_PAIRS``). Motion checks: segments of
0.6 rad (the planners' range) from valid states at the planners' resolution.

    python -m benchmarks.collision [--quick] [--scenes world,perceived]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress, run_main,
                                single_core)

SCENES = ("none", "world", "perceived", "hard")


def _world_scene(robot, seed: int = 0):
    """A person and a table (and maybe a box) from ``trainer.worlds.random_world(seed)`` plus the floor."""
    from service.robot import FLOOR_Z
    from service.scene import Scene
    from trainer.worlds import random_world

    world = random_world(seed, table_probability=1.0, robot=robot)
    kinds: dict[str, int] = {}
    for ob in world.obstacles:
        kind = "human" if ob.name.startswith("human") else "table" if ob.name.startswith("table") else "box"
        kinds[kind] = kinds.get(kind, 0) + 1
    parts = ", ".join(f"{k} ({n} primitives)" for k, n in kinds.items())
    return Scene(world.obstacles, floor_z=FLOOR_Z), f"trainer.worlds seed {seed}: {parts}, floor at z={FLOOR_Z:.2f} m"


def _perceived_scene(robot):
    import json
    from pathlib import Path

    import numpy as np

    from service.camera import Camera
    from service.perception import perceive

    path = Path(__file__).resolve().parents[1] / "examples" / "sample_frame.npz"
    with np.load(path, allow_pickle=False) as f:
        depth, start, camera = f["depth"], f["start"], Camera.from_dict(json.loads(str(f["camera"])))
    seen = perceive(depth, camera, robot, start)
    return seen.scene(), f"perception of examples/sample_frame.npz: {len(seen.occupancy)} voxels of " \
                         f"{seen.occupancy.voxel_size * 100:.0f} cm + floor"


def _hard_scenes(robot, n: int, seed: int):
    """(label, Scene, RobotState, start (7,), goal (7,), description) of the first ``n`` held-out hard problems:
    the occupancy the service perceives from each frame (perceive, then carve at the goal, as the pipeline does)."""
    from benchmarks import truth
    from benchmarks.hard_worlds import HardWorldError, hard_problem
    from service.perception import carve_state, perceive

    truth_robot = truth.TruthRobot.load()
    out, index = [], 0
    while len(out) < n and index < 10 * n + 10:
        try:
            p = hard_problem(seed, index, truth_robot)
        except HardWorldError:
            index += 1
            continue
        state = robot.parse_state(list(p.start), list(p.start.values()))
        seen = carve_state(perceive(p.frame.depth, p.camera, robot, state), robot, state.with_arm(p.goal_arm))
        out.append((f"hard {index}", seen.scene(), state, p.start_arm, p.goal_arm,
                    f"hard problem {index} (seed {seed}: {p.kind}, {p.camera_kind} camera): {len(seen.occupancy)} "
                    f"voxels + floor"))
        index += 1
    return out


def _planner_states(robot, checker, rng, n_plans: int, budget: float, cap: int, args, ends=None):
    """States RRT-Connect (uniform) checks while planning between random valid states in this scene (or
    ``n_plans`` times between the given ``ends`` (start, goal))."""
    import numpy as np

    from service.cli_check import motion_pairs
    from service.planner import PlannerKind, PlanningProblem, PlanSettings, SamplerKind, plan

    recorded: list = []
    original = checker._check  # every state check and motion check goes through it

    def recording(qs, first_hit=False, prefix=False):
        valid = original(qs, first_hit, prefix)
        recorded.append(np.array(qs[: len(valid)], float).reshape(-1, robot.dof))  # the states it decided
        return valid

    if ends is None:
        ends = [q for q, _ in motion_pairs(robot, checker, rng, 2 * n_plans)]
    else:
        ends = list(ends) * n_plans
    checker._check = recording
    try:
        settings = PlanSettings(planner=PlannerKind.RRTCONNECT, sampler=SamplerKind.UNIFORM, time_limit=budget,
                                simplify=True, time_parameterize=False)
        for i in progress(range(n_plans), args, "collecting planner states"):
            plan(PlanningProblem(ends[2 * i], ends[2 * i + 1], checker), settings, rng)
    finally:
        del checker._check  # back to the class's method
    qs = np.concatenate(recorded) if recorded else np.zeros((0, robot.dof))
    if len(qs) > cap:
        qs = qs[rng.choice(len(qs), cap, replace=False)]
    return qs


def _measure(robot, fast, exact, qs, n_exact: int, n_single: int, previous=None):
    import time

    import numpy as np

    from service.cli_check import states_per_second

    fast_rate, fast_v, reached = states_per_second(fast, qs)
    prev_rate, prev_v, prev_reached = states_per_second(previous, qs) if previous is not None else (None, fast_v, None)
    t = time.perf_counter()
    for q in qs[:n_single]:
        fast.is_valid(q)
    single_rate = min(n_single, len(qs)) / max(time.perf_counter() - t, 1e-12)
    sub = qs[:n_exact]
    exact_rate, exact_v, _ = states_per_second(exact, sub)
    return {
        "states": len(qs), "exact_states": len(sub), "valid_fraction": float(fast_v.mean()),
        "exact_per_s": exact_rate, "fast_batch_per_s": fast_rate, "fast_single_per_s": single_rate,
        "reached_fcl_fraction": reached, "speedup_batch": fast_rate / exact_rate,
        "verdict_mismatches": int((exact_v != fast_v[: len(sub)]).sum()),
        # the same fast path with the scene decided from the triangles' side (voxel_side=False: the sixth
        # round's design), on the same states
        "previous_batch_per_s": prev_rate, "previous_reached_fcl_fraction": prev_reached,
        "previous_mismatches_vs_fast": int((prev_v != fast_v).sum()),
    }


def _pair_costs(robot, rng, n_states: int, reps: int = 3):
    """Per self / other-body pair, on uniform states whose pair the pre-pass flags (empty scene, two robot
    states: the default and left arm at zero, head turned, grippers given): microseconds per flagged state
    for the compiled triangle test (compiled_pairs="all") and for FCL on the meshes, best of ``reps``."""
    import time

    import numpy as np

    from service.collision import COMPILED_PAIRS, CollisionChecker
    from service.robot import ARM_BODIES, RobotState

    states = [RobotState.default(), RobotState(arm=np.zeros(7), left=np.zeros(7), head_pan=0.6, right_gripper=0.01,
                                               left_gripper=0.02)]
    acc: dict = {}
    for st in states:
        c = CollisionChecker(robot, state=st, compiled_pairs="all")
        # the routing is switched pair by pair below: this checker's own copies (the shared ones are read-only)
        c._fixed_exact, c._self_exact = c._fixed_exact.copy(), c._self_exact.copy()
        c._pack_call_args()
        f = CollisionChecker(robot, state=st, compiled_pairs="none")
        qs = robot.sample_uniform(rng, n_states)
        c.check(qs[:4])
        nf = len(c._fixed_pairs)
        fe, se = c._fixed_exact.copy(), c._self_exact.copy()
        names = [(ARM_BODIES[i], n) for i, n in c._fixed_pairs] + [(ARM_BODIES[a], ARM_BODIES[b]) for a, b in c._self_pairs]
        c._fixed_exact[:], c._self_exact[:] = False, False
        _, need0, hit0 = c._need(qs)
        for k, name in enumerate(names):
            exact_ok = fe[k] if k < nf else se[k - nf]
            sel = np.nonzero(need0[:, len(ARM_BODIES) + k] & ~hit0)[0]
            if not exact_ok or len(sel) == 0:
                continue
            sub = np.ascontiguousarray(qs[sel])
            kind, i, other = f._checks[len(ARM_BODIES) + k]
            tc, tp, tf = [], [], []
            for _ in range(reps):
                c._fixed_exact[:], c._self_exact[:] = False, False
                t = time.perf_counter()
                poses, _, _ = c._need(sub)
                tp.append(time.perf_counter() - t)
                if k < nf:
                    c._fixed_exact[k] = True
                else:
                    c._self_exact[k - nf] = True
                t = time.perf_counter()
                _, _, hit = c._need(sub)
                tc.append(time.perf_counter() - t)
                t = time.perf_counter()
                hits = 0
                for s_ in range(len(sub)):  # what check() does for a flagged pair
                    f._set_body(i, poses[s_])
                    if kind == 1:
                        hits += f._collide_pair(f._links[i], f._world_objects[other])
                    else:
                        f._set_body(other, poses[s_])
                        hits += f._collide_pair(f._links[i], f._links[other])
                tf.append(time.perf_counter() - t)
            a = acc.setdefault(name, [0, 0.0, 0.0, 0, 0])
            a[0] += len(sub)
            a[1] += max(min(tc) - min(tp), 0.0) * 1e6
            a[2] += min(tf) * 1e6
            a[3] += int(hit.sum())
            a[4] += hits
        c._fixed_exact[:], c._self_exact[:] = fe, se
    out = []
    for (x, y), (n, tc, tf, hc, hf) in sorted(acc.items(), key=lambda kv: -kv[1][2]):
        out.append({"pair": [x, y], "flagged_states": n, "compiled_us": tc / n, "fcl_us": tf / n,
                    "hits_compiled": hc, "hits_fcl": hf, "routed_compiled": frozenset((x, y)) in COMPILED_PAIRS})
    return out


def _body(argv: list[str]) -> int:
    p = parser("collision", __doc__.split("\n\n")[0])
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated subset of " + ", ".join(SCENES))
    p.add_argument("--states", type=positive_int, default=None, help="states per set for the fast path "
                                                            "(default 20000, quick 2000)")
    p.add_argument("--exact-states", type=positive_int, default=None, help="states per set for exact FCL "
                                                                  "(default 2000, quick 200)")
    p.add_argument("--motions", type=positive_int, default=None, help="motion checks per scene (default 300, quick 30)")
    p.add_argument("--no-pin", action="store_true", help="do not bind the process to one CPU")
    p.add_argument("--no-pairs", action="store_true", help="skip the per-pair cost table (compiled vs FCL)")
    p.add_argument("--hard", type=positive_int, default=None, help="held-out hard problems for the `hard` scene "
                                                                    "(default 6, quick 2)")
    args = p.parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    bad = [s for s in scenes if s not in SCENES]
    if bad or not scenes:
        raise UsageError(f"--scenes: unknown scene {bad[0] if bad else '(none given)'}; choose from {', '.join(SCENES)}")
    n_fast = args.states or (2000 if args.quick else 20000)
    n_exact = args.exact_states or (200 if args.quick else 2000)
    n_motions = args.motions or (30 if args.quick else 300)
    cpu = single_core(pin=not args.no_pin)

    import time

    import numpy as np

    from service.cli_check import motion_pairs, motions_per_second
    from service.collision import CollisionChecker
    from service.planner import DEFAULT_MOTION_RESOLUTION
    from service.robot import load_robot
    from service.scene import Scene

    info = machine_info()
    info["pinned_cpu"] = cpu
    robot = load_robot()
    rng = np.random.default_rng(args.seed)
    results: dict = {"robot_triangles": int(sum(len(m.faces) for m in robot.link_meshes)), "scenes": {}}
    rows, motion_rows = [], []
    jobs = []  # (name, scene, robot state or None, planner ends or None, description)
    for name in scenes:
        if name == "none":
            jobs.append((name, Scene(), None, None, "no obstacles: the arm vs itself and the fixed bodies"))
        elif name == "world":
            scene, described = _world_scene(robot)
            jobs.append((name, scene, None, None, described))
        elif name == "perceived":
            scene, described = _perceived_scene(robot)
            jobs.append((name, scene, None, None, described))
        else:
            for label, scene, state, start, goal, described in _hard_scenes(
                    robot, args.hard or (2 if args.quick else 6), args.seed):
                jobs.append((label, scene, state, [start, goal], described))
    for name, scene, state, ends, described in progress(jobs, args, "scenes"):
        t = time.perf_counter()
        fast = CollisionChecker(robot, scene, fast=True, state=state)
        build = time.perf_counter() - t
        previous = CollisionChecker(robot, scene, fast=True, voxel_side=False, state=state)
        # The exact checker never uses the pre-pass grids: a coarse pitch saves building them.
        exact = CollisionChecker(robot, scene, fast=False, scene_pitch=0.2, state=state)
        warm = robot.sample_uniform(rng, 8)
        fast.check(warm)
        exact.check(warm)
        previous.check(warm)
        entry: dict = {"description": described, "fast_checker_build_s": build, "sets": {}}
        sets = {"uniform": robot.sample_uniform(rng, n_fast)}
        if name != "none":
            sets["planner"] = _planner_states(robot, fast, rng, 3 if args.quick else 12, 0.2 if args.quick else 0.5,
                                              n_fast, args, ends)
        for set_name, qs in sets.items():
            m = _measure(robot, fast, exact, qs, n_exact, min(len(qs), 500 if args.quick else 3000), previous)
            entry["sets"][set_name] = m
            rows.append((name, set_name, m["states"], f"{100 * m['valid_fraction']:.0f}%", m["exact_per_s"],
                         m["previous_batch_per_s"], f"{100 * m['previous_reached_fcl_fraction']:.1f}%",
                         m["fast_batch_per_s"], m["fast_single_per_s"], f"{100 * m['reached_fcl_fraction']:.1f}%",
                         f"{m['speedup_batch']:.1f}x", f"{m['verdict_mismatches']}/{m['exact_states']}"))
        pairs = motion_pairs(robot, fast, rng, n_motions)
        f_rate, f_ok = motions_per_second(fast, pairs, DEFAULT_MOTION_RESOLUTION)
        n_ex = max(1, n_motions // 5)
        e_rate, _ = motions_per_second(exact, pairs[:n_ex], DEFAULT_MOTION_RESOLUTION)
        entry["motions"] = {"n": len(pairs), "n_exact": n_ex, "length_rad": 0.6,
                            "resolution_rad": DEFAULT_MOTION_RESOLUTION, "valid_fraction": f_ok,
                            "fast_per_s": f_rate, "exact_per_s": e_rate}
        motion_rows.append((name, len(pairs), f"{100 * f_ok:.0f}%", e_rate, f_rate))
        results["scenes"][name] = entry

    md = [f"Robot: Baxter right arm, {results['robot_triangles']:,} collision-mesh triangles on the moving bodies; "
          f"one core{f' (pinned to CPU {cpu})' if cpu is not None else ''}, NUMBA/OMP threads 1.", ""]
    for name, entry in results["scenes"].items():
        md.append(f"- `{name}`: {entry['description']} (fast checker built in {entry['fast_checker_build_s']:.2f} s)")
    md += ["", "State checks (states/s; exact on the first exact-states of each set):", "",
           md_table(("scene", "states", "n", "valid", "exact FCL", "fast, triangle side", "reach FCL (triangle side)",
                     "fast, batch 256", "fast, 1 per call", "reach FCL", "speed-up", "mismatches"), rows),
           "", f"Motion checks (0.6 rad segments from valid states, every {DEFAULT_MOTION_RESOLUTION} rad; motions/s):",
           "", md_table(("scene", "motions", "free", "exact FCL", "fast path"), motion_rows)]
    if not args.no_pairs:
        costs = _pair_costs(robot, rng, 2000 if args.quick else 8000)
        results["pair_costs"] = costs
        md += ["", "Self and other-body pairs the pre-pass flags (uniform states, empty scene, default state and "
                   "left arm at zero / head 0.6 / grippers given): microseconds per flagged state, compiled "
                   "triangle test vs FCL on the meshes (python-fcl call included), best of 3; `routed` = "
                   "COMPILED_PAIRS sends the pair to the compiled test:", "",
               md_table(("pair", "flagged", "compiled us", "FCL us", "hits (compiled/FCL)", "routed"),
                        [(f"{c['pair'][0]} / {c['pair'][1]}", c["flagged_states"], f"{c['compiled_us']:.1f}",
                          f"{c['fcl_us']:.1f}", f"{c['hits_compiled']}/{c['hits_fcl']}",
                          "compiled" if c["routed_compiled"] else "FCL") for c in costs])]
    return finish("collision", args, info, results, "\n".join(md))


def main(argv: list[str] | None = None) -> int:
    return run_main("collision", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
