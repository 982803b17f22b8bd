"""service.collision with real FCL: scene contacts, self-collision, fast path == exact FCL, motions, bad input."""

from __future__ import annotations

import time

import fcl
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from service._pairs import TOUCH
from service.collision import CollisionChecker, CollisionInputError
from service.scene import FULL_CELL, Box, Capsule, Cylinder, MeshObstacle, Scene, Sphere, VoxelOccupancy, translation

from .engine_helpers import direct_robot_hits, empty_checker, free_states, link_points, robot, sphere_centres

# An extended arm (forearm and wrist in front of the robot) and the same arm folded up and back.
EXTENDED = np.array([0.0, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])
FOLDED = np.array([0.0, -1.2, 0.0, 2.5, 0.0, -1.0, 0.0])


@pytest.fixture(scope="module")
def empty():
    return empty_checker()


@pytest.fixture(scope="module")
def forearm_box():
    """A 10 cm box where the extended arm's lower forearm is."""
    return Box((0.1, 0.1, 0.1), translation(link_points(EXTENDED, 5).mean(0)))


# ----------------------------------------------------------------------------- scene contacts


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "exact"])
def test_arm_through_a_box_collides_and_folded_arm_is_free(forearm_box, fast):
    r = robot()
    checker = CollisionChecker(r, Scene((forearm_box,)), fast=fast)
    assert empty_checker(fast).check(np.array([EXTENDED, FOLDED])).all()  # both free without the box
    assert not checker.is_valid(EXTENDED)
    assert checker.is_valid(FOLDED)
    np.testing.assert_array_equal(checker.check(np.array([EXTENDED, FOLDED, EXTENDED])), [False, True, False])


def test_box_moved_away_frees_the_extended_arm(forearm_box):
    far = Box(forearm_box.size, translation(forearm_box.pose[:3, 3] + [0.0, 0.0, 0.6]))
    assert CollisionChecker(robot(), Scene((far,))).is_valid(EXTENDED)
    assert CollisionChecker(robot(), Scene((far,)), fast=False).is_valid(EXTENDED)


def test_every_primitive_kind_is_hit_where_the_wrist_is():
    q = EXTENDED
    c = link_points(q, 6).mean(0)
    obstacles = [
        Box((0.05, 0.05, 0.05), translation(c)),
        Sphere(0.03, translation(c)),
        Capsule(0.02, 0.05, translation(c)),
        Cylinder(0.02, 0.05, translation(c)),
        MeshObstacle(trimesh.creation.icosphere(1, 0.03).vertices, trimesh.creation.icosphere(1, 0.03).faces,
                     translation(c)),
        VoxelOccupancy(np.array([c]), 0.03),
    ]
    for ob in obstacles:
        for fast in (True, False):
            assert not CollisionChecker(robot(), Scene((ob,)), fast=fast).is_valid(q), (type(ob).__name__, fast)
        moved = Scene((Box((0.05, 0.05, 0.05), translation(c + [0.0, 0.0, 0.8])),))
        assert CollisionChecker(robot(), moved).is_valid(q)


def test_floor_collides_only_below_the_lowest_link():
    q = EXTENDED
    lowest = min(link_points(q, i)[:, 2].min() for i in range(7))
    assert not CollisionChecker(robot(), Scene(floor_z=lowest + 0.02)).is_valid(q)
    assert not CollisionChecker(robot(), Scene(floor_z=lowest + 0.02), fast=False).is_valid(q)
    assert CollisionChecker(robot(), Scene(floor_z=lowest - 0.02)).is_valid(q)
    assert CollisionChecker(robot(), Scene(floor_z=lowest - 0.02), fast=False).is_valid(q)


# ----------------------------------------------------------------------------- self-collision


def test_wrist_hitting_shoulder_or_torso_is_invalid_and_fcl_agrees(empty):
    """Search random states for ones where the wrist touches the torso or a shoulder body; FCL says so directly."""
    r = robot()
    exact = empty_checker(fast=False)
    rng = np.random.default_rng(11)
    qs = r.sample_uniform(rng, 3000)
    invalid = qs[~empty.check(qs)]
    assert len(invalid) > 100
    wrist_cases = []
    for q in invalid:
        hits = direct_robot_hits(q)
        assert hits, "the checker says invalid but no FCL pair collides"
        if any(a in ("right_wrist", "r_gripper_l_finger", "r_gripper_r_finger")
               and other in ("torso", "right_upper_shoulder", "right_lower_shoulder") for a, other in hits):
            wrist_cases.append(q)
        if len(wrist_cases) == 3:
            break
    assert len(wrist_cases) == 3
    assert not exact.check(np.array(wrist_cases)).any()


def test_arm_against_itself_alone_is_checked():
    """A state where only arm-arm pairs touch (no fixed body, no scene) is still invalid."""
    r = robot()
    rng = np.random.default_rng(5)
    found = None
    empty = empty_checker()
    for _ in range(10):
        qs = r.sample_uniform(rng, 2000)
        for q in qs[~empty.check(qs)]:
            hits = direct_robot_hits(q)
            if hits and all(other.startswith(("right_", "r_gripper")) for _, other in hits):
                found = q
                break
        if found is not None:
            break
    assert found is not None, "no purely self-colliding state found"
    assert not empty.is_valid(found)
    assert not empty_checker(fast=False).is_valid(found)


def test_checker_and_direct_fcl_agree_on_random_states(empty):
    r = robot()
    rng = np.random.default_rng(21)
    qs = r.sample_uniform(rng, 400)
    verdict = empty.check(qs)
    assert 20 < (~verdict).sum() < 380
    for q, ok in zip(qs, verdict):
        assert (len(direct_robot_hits(q)) == 0) == ok


def test_self_collision_free_fraction_is_well_above_eight_percent(empty):
    qs = robot().sample_uniform(np.random.default_rng(2024), 5000)
    frac = float(empty.check(qs).mean())
    print(f"\nself-collision-free fraction of uniform random states: {frac:.3f} (n=5000)")
    assert frac > 0.5, frac


# ----------------------------------------------------------------------------- fast == exact


def _near_states(rng, distance_fn, n_near=5000, n_random=1000, batch=6000, within=0.02):
    """States with some bounding sphere within ``within`` (2 cm) of the obstacles (by ``distance_fn``),
    plus random ones."""
    r = robot()
    near, rand = [], []
    while sum(map(len, near)) < n_near or sum(map(len, rand)) < n_random:
        qs = r.sample_uniform(rng, batch)
        c, rad = sphere_centres(qs)
        d = (distance_fn(c.reshape(-1, 3)).reshape(c.shape[:2]) - rad).min(axis=1)
        near.append(qs[d < within])
        rand.append(qs[d >= within])
    return np.concatenate([np.concatenate(near)[:n_near], np.concatenate(rand)[:n_random]])


def _primitive_scene(rng):
    anchors = free_states(rng, 5)
    at = [link_points(q, link).mean(0) for q, link in zip(anchors, (6, 5, 4, 3, 6))]
    ico = trimesh.creation.icosphere(1, 0.07)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))
    pose = rot.copy()
    pose[:3, 3] = at[2]
    obstacles = (
        Box((0.15, 0.1, 0.2), translation(at[0])),
        Sphere(0.08, translation(at[1])),
        Capsule(0.05, 0.3, pose),
        Cylinder(0.06, 0.25, translation(at[3])),
        MeshObstacle(ico.vertices, ico.faces, translation(at[4])),
    )

    def dist(p):
        d = np.min([ob.signed_distance(p) for ob in obstacles[:4]], axis=0)
        return np.minimum(d, np.linalg.norm(p - at[4], axis=1) - 0.07)

    return Scene(obstacles), dist


def _voxel_scene(rng):
    v = 0.03
    anchors = free_states(rng, 3)
    centres = []
    for q in anchors:
        c = np.round(link_points(q, 5).mean(0) / v) * v
        block = np.stack(np.meshgrid(*[np.arange(-3, 4)] * 3, indexing="ij"), -1).reshape(-1, 3) * v + c
        centres.append(block[rng.random(len(block)) < 0.5])  # irregular: holes and ragged columns
    centres = np.unique(np.round(np.concatenate(centres) + 0.0071, 6), axis=0)  # off the origin lattice
    tree = cKDTree(centres)

    def dist(p):
        return tree.query(p)[0] - v * np.sqrt(3) / 2

    return Scene((VoxelOccupancy(centres, v),)), dist


def _trimmed_voxel_scene(rng):
    """The voxel scene with a random half of its voxels trimmed to random sub-cell masks (perception's
    rule 8 leaves such voxels): the compiled sub-cell tests must agree with FCL on the sub-cell boxes."""
    scene, _ = _voxel_scene(rng)
    occ = scene.obstacles[0]
    cells = np.full(len(occ), FULL_CELL, np.uint32)
    part = rng.random(len(occ)) < 0.5
    bits = rng.random((int(part.sum()), 27)) < 0.4
    bits[:, 13] = True  # never empty
    cells[part] = (bits * (np.uint32(1) << np.arange(27, dtype=np.uint32))).sum(axis=1).astype(np.uint32)
    trimmed = VoxelOccupancy(occ.centers, occ.voxel_size, cells=cells)
    s = occ.voxel_size / 3
    sub_centres = np.concatenate([trimmed.sub_boxes()[0]] + [occ.centers[cells == FULL_CELL] + (np.array(abc) - 1) * s
                                                            for abc in np.ndindex(3, 3, 3)])
    tree = cKDTree(sub_centres)

    def dist(p):
        return tree.query(p)[0] - s * np.sqrt(3) / 2

    return Scene((trimmed,)), dist


def _floor_scene(rng):
    anchor = free_states(rng, 1)[0]
    box = Box((0.2, 0.2, 0.2), translation(link_points(anchor, 6).mean(0)))
    floor = -0.35

    def dist(p):
        return np.minimum(p[:, 2] - floor, box.signed_distance(p))

    return Scene((box,), floor_z=floor), dist


@pytest.mark.parametrize("make", [_primitive_scene, _voxel_scene, _trimmed_voxel_scene, _floor_scene],
                         ids=["primitives", "voxels", "trimmed-voxels", "floor"])
def test_fast_path_equals_exact_fcl_near_obstacles(make):
    rng = np.random.default_rng(99)
    scene, dist = make(rng)
    qs = _near_states(rng, dist)
    assert len(qs) >= 6000
    fast = CollisionChecker(robot(), scene)
    exact = CollisionChecker(robot(), scene, fast=False)
    vf = fast.check(qs)
    ve = exact.check(qs)
    mismatch = np.nonzero(vf != ve)[0]
    assert len(mismatch) == 0, f"{len(mismatch)} verdicts differ, e.g. state {qs[mismatch[0]].tolist()}"
    # both verdicts are well represented and the fast path really skipped FCL work (these states are
    # within 2 cm of contact by their spheres, so most of them do need FCL)
    assert 0.1 < ve.mean() < 0.9, ve.mean()
    assert fast.stats.exact_states < 0.97 * len(qs)
    assert fast.stats.fcl_calls < exact.stats.fcl_calls
    print(f"\n{make.__name__}: {len(qs)} states, {ve.mean():.2f} free, fast path sent "
          f"{fast.stats.exact_states} states to FCL")


def test_fast_path_equals_exact_fcl_against_the_robot_itself():
    """Self and other-body contacts (left arm at zero, head turned, gripper half open): 5,000 random states,
    the fast verdict equals FCL on the meshes (with the three scenes above: > 20,000 near-contact states)."""
    from service.robot import RobotState

    state = RobotState(arm=np.zeros(7), left=np.zeros(7), head_pan=0.6, right_gripper=0.01, left_gripper=0.02)
    qs = robot().sample_uniform(np.random.default_rng(31), 5000)
    fast = CollisionChecker(robot(), state=state)
    exact = CollisionChecker(robot(), state=state, fast=False)
    vf, ve = fast.check(qs), exact.check(qs)
    assert np.array_equal(vf, ve), f"{int((vf != ve).sum())} verdicts differ"
    assert 0.1 < ve.mean() < 0.95
    assert fast.stats.exact_states < 0.6 * len(qs)


def test_each_run_of_triangles_lies_in_its_sphere_and_its_slab():
    """The kernel skips a run's triangles when a cube misses the run's sphere or its slab (unit normal n,
    n . x within [lo, hi]): every vertex of every packed run (fingers moved into the wrist frame too) lies
    in both, and the slabs are thin (a run is a small patch of surface)."""
    c = CollisionChecker(robot())
    p = c._packed
    runs, tris, tidx = p["runs"], p["tris"], p["tidx"]
    assert runs.shape[1] == 11
    thickness = []
    for u in range(len(runs)):
        v = tris[tidx[int(runs[u, 4]):int(runs[u, 5])]].reshape(-1, 3)
        assert len(v)
        assert (np.linalg.norm(v - runs[u, :3], axis=1) <= runs[u, 3] + 1e-12).all()
        n = runs[u, 6:9]
        assert abs(np.linalg.norm(n) - 1.0) < 1e-9
        proj = v @ n
        assert proj.min() >= runs[u, 9] and proj.max() <= runs[u, 10], u
        thickness.append(runs[u, 10] - runs[u, 9])
    assert np.median(thickness) < 0.5 * np.median(2 * runs[:, 3])


def test_sphere_groups_partition_each_bodys_spheres_and_hold_them():
    """The pre-pass clears a group of a body's spheres against the robot's other bodies by the group's bounding
    sphere: each body's spheres fall in its groups exactly once, and each group's sphere holds every member."""
    from service.collision import sphere_groups

    c = CollisionChecker(robot())
    p = c._packed
    sc, sr, boff = p["sc"], p["sr"], p["boff"]
    g = sphere_groups(sc, sr, boff)
    for key in ("gsc", "gsr", "gboff", "gmoff", "gmem"):
        np.testing.assert_array_equal(g[key], p[key])  # what the checker packed
    for b in range(len(boff) - 1):
        members = g["gmem"][g["gmoff"][g["gboff"][b]]:g["gmoff"][g["gboff"][b + 1]]]
        assert sorted(members.tolist()) == list(range(boff[b], boff[b + 1]))
        assert g["gboff"][b + 1] - g["gboff"][b] == min(3, boff[b + 1] - boff[b])
    for u in range(len(g["gsr"])):
        k = g["gmem"][g["gmoff"][u]:g["gmoff"][u + 1]]
        reach = np.linalg.norm(sc[k] - g["gsc"][u], axis=1) + sr[k]
        assert (reach <= g["gsr"][u] + 1e-12).all()
    assert g["gsr"].max() < 2 * max(np.ptp(sc[boff[b]:boff[b + 1]], axis=0).max() for b in range(len(boff) - 1))


def _near_body_states(checker_none: CollisionChecker, rng, n: int, batch: int = 4000):
    """States whose self or other-body pairs the pre-pass cannot clear (their spheres overlap), drawn
    uniformly; (M, 7) with M >= n."""
    nb = 9
    out = []
    while sum(map(len, out)) < n:
        qs = robot().sample_uniform(rng, batch)
        _, need, hit = checker_none._need(qs)
        out.append(qs[need[:, nb:].any(axis=1) & ~hit])
    return np.concatenate(out)[:n]


def _min_pair_distance(exact: CollisionChecker, q: np.ndarray) -> float:
    """FCL distance (m) between the meshes of the closest checked self or other-body pair at state q (7,)."""
    poses = exact.robot.fk(q[None])[0]
    best = np.inf
    for kind, i, other in exact._checks:
        if kind == 0:
            continue
        a = exact._set_body(i, poses)
        b = exact._world_objects[other] if kind == 1 else exact._set_body(other, poses)
        req = fcl.DistanceRequest()
        best = min(best, fcl.distance(a, b, req, fcl.DistanceResult()))
        if best <= 0.0:
            return 0.0
    return best


@pytest.mark.parametrize("grip", ["closed", "open", "envelope"])
def test_compiled_pair_test_equals_fcl_near_self_and_other_bodies(grip):
    """Every self and other-body pair through the compiled triangle test (compiled_pairs="all"), left arm and
    head at random poses, fingers closed / open / enveloped: on > 7,000 states per case whose pairs the
    spheres cannot clear (with the three scenes above > 20,000 near-contact states in all), the verdict
    equals FCL's on the meshes, state by state (never "free" where FCL finds contact; "collision" where FCL
    finds a gap only when that gap is below TOUCH, 10 um), and FCL is never called for them."""
    from service.robot import RobotState

    rng = np.random.default_rng({"closed": 3, "open": 4, "envelope": 5}[grip])
    opening = {"closed": 0.0, "open": 0.020833, "envelope": None}[grip]
    lim = robot().joint_limits
    checked, hairs, distances = 0, 0, []
    for _ in range(3):  # three random robot states (left arm, head)
        state = RobotState(arm=np.zeros(7), left=rng.uniform(lim[:, 0], lim[:, 1]), head_pan=rng.uniform(-1.0, 1.0),
                           right_gripper=opening, left_gripper=rng.choice([None, 0.0, 0.02]))
        compiled = CollisionChecker(robot(), state=state, compiled_pairs="all")
        none = CollisionChecker(robot(), state=state, compiled_pairs="none")
        exact = CollisionChecker(robot(), state=state, fast=False)
        qs = _near_body_states(none, rng, 2400)
        vc, ve = compiled.check(qs), exact.check(qs)
        unsafe = np.nonzero(vc & ~ve)[0]
        assert len(unsafe) == 0, f"{len(unsafe)} states called free that FCL finds in contact, e.g. {qs[unsafe[0]].tolist()} at {state}"
        # the only other difference allowed: "collision" where FCL's meshes are less than TOUCH apart
        gaps = [_min_pair_distance(exact, qs[k]) for k in np.nonzero(~vc & ve)[0]]
        assert all(d < TOUCH for d in gaps), f"refused with the meshes {max(gaps)} m apart at {state}"
        hairs += len(gaps)
        # the compiled test decided them all (empty scene: nothing else could reach FCL)
        assert compiled.stats.fcl_calls == 0
        assert compiled.pair_counts[0] > len(qs)
        assert 0.2 < ve.mean() < 0.9, ve.mean()
        # near contact: the free ones' closest pair (FCL distance) is mostly within 2 cm
        free = np.nonzero(ve)[0][:60]
        distances += [_min_pair_distance(exact, qs[k]) for k in free]
        checked += len(qs)
    assert checked >= 7000
    assert np.median(distances) < 0.02, np.median(distances)
    assert hairs <= 0.001 * checked
    print(f"\n{grip}: {checked} states, {hairs} refused by a hair (< {TOUCH * 1e6:.0f} um), closest free pair: "
          f"median {1000 * np.median(distances):.1f} mm")


# ----------------------------------------------------------------------------- motions and paths


def _thin_plate_problem():
    """A 6 mm plate across the wrist's path halfway along a right_s0 sweep."""
    q0 = np.array([-0.3, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])
    q1 = q0.copy()
    q1[0] = 0.3
    mid = 0.5 * (q0 + q1)
    c = link_points(mid, 6).mean(0)
    eps = 1e-3
    a, b = q0.copy(), q0.copy()
    a[0], b[0] = -eps, eps
    tangent = link_points(b, 6).mean(0) - link_points(a, 6).mean(0)
    x = tangent / np.linalg.norm(tangent)
    y = np.cross([0.0, 0.0, 1.0], x)
    y /= np.linalg.norm(y)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, np.cross(x, y), c
    return q0, q1, mid, Scene((Box((0.006, 0.06, 0.06), pose),))


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "exact"])
def test_motion_valid_finds_a_thin_obstacle_mid_segment(fast):
    q0, q1, mid, scene = _thin_plate_problem()
    checker = CollisionChecker(robot(), scene, fast=fast)
    assert checker.is_valid(q0) and checker.is_valid(q1)
    assert not checker.is_valid(mid)
    assert not checker.motion_valid(q0, q1, 0.01)
    assert not checker.motion_valid(q1, q0, 0.01)
    # a step as long as the segment checks only the end state and misses the plate
    assert checker.motion_valid(q0, q1, 0.6)
    # the contact is one interval in the middle; the segment up to it is free
    ts = np.linspace(0.0, 1.0, 301)
    ok = CollisionChecker(robot(), scene, fast=False).check(q0 + ts[:, None] * (q1 - q0))
    bad = np.nonzero(~ok)[0]
    assert len(bad) and np.all(np.diff(bad) == 1) and 0.2 < ts[bad[0]] < 0.5 < ts[bad[-1]] < 0.8
    assert checker.motion_valid(q0, q0 + ts[bad[0] - 1] * (q1 - q0), 0.01)
    assert checker.motion_valid(q1, q0 + ts[bad[-1] + 1] * (q1 - q0), 0.01)


def test_motion_check_in_one_pass_equals_every_state_checked_by_fcl():
    """motion_valid runs one compiled pass that stops at the first contact: on 300 segments near a voxel scene
    (trimmed voxels, the floor and the robot itself in reach) its verdict equals exact FCL on every state of
    the same discretisation."""
    rng = np.random.default_rng(7)
    scene, dist = _trimmed_voxel_scene(rng)
    scene = Scene(scene.obstacles, floor_z=-0.4)
    fast = CollisionChecker(robot(), scene)
    exact = CollisionChecker(robot(), scene, fast=False)
    starts = _near_states(rng, dist, n_near=300, n_random=0)
    starts = starts[exact.check(starts)][:150]
    ends = np.clip(starts + rng.normal(0.0, 0.3, starts.shape), *robot().joint_limits.T)
    agree = verdicts = 0
    for q0, q1 in zip(starts, ends):
        steps = max(1, int(np.ceil(np.max(np.abs(q1 - q0)) / 0.01)))
        truth = bool(exact.check(q0 + (np.arange(1, steps + 1) / steps)[:, None] * (q1 - q0)).all())
        got = fast.motion_valid(q0, q1, 0.01)
        agree += got == truth
        verdicts += truth
    assert agree == len(starts), f"{len(starts) - agree} of {len(starts)} motion verdicts differ"
    assert 0.1 * len(starts) < verdicts < 0.9 * len(starts)  # both outcomes well represented


def test_path_valid_batches_and_deadline():
    q0, q1, mid, scene = _thin_plate_problem()
    checker = CollisionChecker(robot(), scene)
    detour = mid + np.array([0.0, -0.6, 0.0, 0.0, 0.0, 0.0, 0.0])  # lift the arm over the plate
    assert checker.is_valid(detour)
    assert checker.path_valid(np.array([q0, detour, q1]), 0.01) is True
    assert checker.path_valid(np.array([q0, q1]), 0.01) is False
    assert checker.path_valid(np.array([q0, q1]), 0.01, deadline=time.perf_counter() - 1.0) is None
    assert checker.path_valid(np.array([q0, detour, q1]), 0.01, deadline=time.perf_counter() + 60.0) is True


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "qs",
    [np.zeros((3, 6)), np.zeros((2, 3, 7)), np.zeros(6), np.zeros((0, 8)), np.zeros((4, 8))],
    ids=["N6", "3d", "len6", "empty8", "N8"],
)
def test_check_wrong_shape_raises(empty, qs):
    with pytest.raises(CollisionInputError):
        empty.check(qs)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_check_non_finite_raises(empty, bad):
    qs = np.zeros((3, 7))
    qs[1, 2] = bad
    with pytest.raises(CollisionInputError):
        empty.check(qs)
    with pytest.raises(CollisionInputError):
        empty.is_valid(qs[1])


def test_motion_valid_non_finite_state_raises_typed_error(empty):
    q = np.full(7, np.nan)
    with pytest.raises(CollisionInputError):
        empty.motion_valid(EXTENDED, q, 0.01)
    with pytest.raises(CollisionInputError):
        empty.path_valid(np.array([EXTENDED, q]), 0.01)


@pytest.mark.parametrize("resolution", [0.0, -0.01, np.nan])
def test_non_positive_resolution_raises_typed_error(empty, resolution):
    # A negative resolution must not silently turn into "check the end state only".
    with pytest.raises(CollisionInputError):
        empty.motion_valid(EXTENDED, FOLDED, resolution)
    with pytest.raises(CollisionInputError):
        empty.path_valid(np.array([EXTENDED, FOLDED]), resolution)


def test_path_valid_wrong_shape_raises_typed_error(empty):
    with pytest.raises(CollisionInputError):
        empty.path_valid(EXTENDED, 0.01)  # one state, not an (M, 7) path
    with pytest.raises(CollisionInputError):
        empty.path_valid(np.zeros((3, 6)), 0.01)


# ----------------------------------------------------------------------------- the voxel-side scene test


def test_arm_distance_grid_is_a_lower_bound_of_the_true_distance():
    """The vendored grid of a finger (what the kernel looks up) never exceeds the true distance from a point to
    the mesh, at random points within 5 cm of it; and it is not vacuous (it clears points 2 cm away)."""
    from service._prepass import ARM_GRID_UNIT
    from service.collision import arm_grids

    rob = robot()
    key = "r_gripper_l_finger"
    grid = arm_grids(rob)[key]
    mesh = rob.body_meshes[key]
    rng = np.random.default_rng(3)
    pts = rng.uniform(mesh.bounds[0] - 0.05, mesh.bounds[1] + 0.05, (1500, 3))
    _, true, _ = trimesh.proximity.closest_point(mesh, pts)
    idx = np.floor((pts - grid.lo) / grid.h + 0.5).astype(int)
    inside = np.all((idx >= 0) & (idx < np.array(grid.lower.shape)), axis=1)
    bound = np.full(len(pts), grid.outside)
    bound[inside] = grid.lower[tuple(idx[inside].T)] * ARM_GRID_UNIT
    assert np.all(bound <= true + 1e-9), float((bound - true).max())
    far = true > 0.02
    assert far.sum() > 100 and np.mean(bound[far] > 0.01) > 0.9


def test_probes_are_points_of_the_mesh():
    """A probe inside an occupied cube proves a contact only if it lies on the body's mesh: every probe is one
    of its triangles' vertices."""
    from service.collision import child_probes, robot_geometry

    rob = robot()
    for key in ("right_wrist", "r_gripper_r_finger@envelope"):
        probes = child_probes(rob, key)
        verts = robot_geometry(rob).triangles[key][0].reshape(-1, 3)
        d, _ = cKDTree(verts).query(probes)
        assert d.max() < 1e-12
        assert len(probes) == 4 * len(robot_geometry(rob).spheres[key][3])


@pytest.mark.parametrize("make", [_voxel_scene, _trimmed_voxel_scene], ids=["voxels", "trimmed-voxels"])
def test_voxel_side_and_triangle_side_scene_tests_agree_with_fcl(make):
    """The default scene test (each voxel against the body's distance grid, probes first) and the earlier
    one (every triangle of a child against the voxels) give FCL's verdict on 4,000 states within 2 cm of
    contact; the voxel-side checker really has its grids (the feature is on)."""
    rng = np.random.default_rng(7)
    scene, dist = make(rng)
    qs = _near_states(rng, dist, n_near=3000, n_random=1000)
    voxel_side = CollisionChecker(robot(), scene)
    triangle_side = CollisionChecker(robot(), scene, voxel_side=False)
    assert voxel_side._arm_grid_args[1].shape[0] == 9 and triangle_side._arm_grid_args[1].shape[0] == 0
    exact = CollisionChecker(robot(), scene, fast=False).check(qs)
    np.testing.assert_array_equal(voxel_side.check(qs), exact)
    np.testing.assert_array_equal(triangle_side.check(qs), exact)
    assert 0.1 < exact.mean() < 0.9


def test_free_prefix_is_the_index_of_the_first_state_in_collision_in_order(forearm_box):
    """free_prefix (a CONNECT's whole line in one call) counts the free states before the first one in
    collision *in order*, also when that one is in self-collision (decided after the compiled pass) and a later
    state hits the scene (which ends the compiled pass): sequences of free, self-colliding and
    scene-colliding states, against check()'s per-state verdicts."""
    scene = Scene((forearm_box,))
    checker = CollisionChecker(robot(), scene)
    rng = np.random.default_rng(5)
    qs = robot().sample_uniform(rng, 3000)
    scene_free = CollisionChecker(robot(), Scene()).check(qs)
    valid = checker.check(qs)
    self_hit = qs[~scene_free]  # in collision with the robot itself
    scene_hit = qs[scene_free & ~valid]
    free = qs[valid]
    assert len(self_hit) > 50 and len(scene_hit) > 5 and len(free) > 50
    for _ in range(300):
        parts = [free[rng.integers(len(free), size=rng.integers(0, 4))],
                 self_hit[rng.integers(len(self_hit), size=1)], scene_hit[rng.integers(len(scene_hit), size=1)]]
        seq = np.concatenate([parts[0]] + ([parts[1], parts[2]] if rng.random() < 0.5 else [parts[2], parts[1]]))
        ref = checker.check(seq)
        assert checker.free_prefix(seq) == int(np.argmin(ref)), ref
    assert checker.free_prefix(free[:7]) == 7


def test_occupancy_table_is_the_summed_volume_of_the_voxels():
    from service._prepass import near_planes, occupancy_table

    rng = np.random.default_rng(11)
    centres = rng.integers(0, 40, (3000, 3)) * 0.03 + 0.015 - 0.9
    cells = rng.integers(0, 2**27, len(centres)).astype(np.uint32)
    cells[:10] = 0  # an empty sub-cell mask still counts in the table (it only prunes)
    table, grid, lo, near = occupancy_table(centres, 0.03, cells)
    np.testing.assert_array_equal(lo, centres.min(0) - 0.015)
    idx = np.floor((centres - lo) / 0.03 + 1e-6).astype(np.int64)
    occ = np.zeros(idx.max(0) + 1, np.int64)
    occ[tuple(idx.T)] = 1
    ref = np.zeros(tuple(np.array(occ.shape) + 1), np.int64)
    ref[1:, 1:, 1:] = occ.cumsum(0).cumsum(1).cumsum(2)
    np.testing.assert_array_equal(table, ref)
    expect = np.zeros(occ.shape, np.uint32)
    expect[tuple(idx.T)] = cells
    np.testing.assert_array_equal(grid, expect)
    # the bit planes count every voxel as the table does, an empty sub-cell mask too
    np.testing.assert_array_equal(near, near_planes(occ))

def test_near_planes_hold_the_chebyshev_distance_to_the_nearest_occupied_voxel():
    """Plane d of ``near_planes`` marks exactly the cells within Chebyshev distance d of an occupied cell
    (brute force), on grids whose z size is below, at and above one 64-bit word, and past the last cell of
    a word's row (the cells the grid's top face query lands in)."""
    from service._prepass import near_planes

    rng = np.random.default_rng(21)
    for shape in [(20, 17, 70), (9, 11, 64), (13, 5, 130), (6, 7, 3)]:
        grid = (rng.random(shape) < 0.004).astype(np.uint32)
        grid[rng.integers(shape[0]), rng.integers(shape[1]), shape[2] - 1] = 7  # a sub-cell mask counts too
        planes = near_planes(grid, cap=5)
        occ = np.argwhere(grid)
        nw = planes.shape[3]
        cells = np.stack([rng.integers(0, n, 4000) for n in shape[:2]] + [rng.integers(0, nw * 64, 4000)], 1)
        dist = np.abs(cells[:, None, :] - occ[None]).max(2).min(1)
        for d in range(planes.shape[0]):
            bit = (planes[d, cells[:, 0], cells[:, 1], cells[:, 2] >> 6] >> (cells[:, 2] & 63).astype(np.uint64)) & np.uint64(1)
            np.testing.assert_array_equal(bit.astype(bool), dist <= d, err_msg=f"{shape} plane {d}")


def test_near_planes_never_clear_a_sphere_whose_box_holds_a_voxel():
    """``_voxels_within`` may say "no voxel near" only where the summed-volume count of the sphere's box is 0:
    random spheres, centres on cell faces and on the grid's border, radii at whole numbers of cells."""
    from service._prepass import _voxel_box, _voxels_within, near_planes, occupancy_table

    rng = np.random.default_rng(22)
    vs = 0.03
    idx = np.argwhere(rng.random((40, 30, 70)) < 0.01)
    table, grid, lo, planes = occupancy_table((idx + 0.5) * vs + 0.1, vs)
    extent = np.array(grid.shape) * vs
    pts = lo - 0.1 + rng.random((60000, 3)) * (extent + 0.2)
    pts[:3000] = lo + np.round((pts[:3000] - lo) / vs) * vs  # on cell faces
    rad = rng.choice([0.01, 0.03, 0.045, 0.06, 0.0899999999, 0.09, 0.12, 0.2, 0.3], len(pts))
    cleared = empty = 0
    for p, r in zip(pts, rad):
        count = _voxel_box(table, lo, vs, p[0], p[1], p[2], r)[6]
        empty += count == 0
        if not _voxels_within(planes, lo, 1.0 / vs, p[0], p[1], p[2], r):
            cleared += 1
            assert count == 0, (p, r)
    assert cleared > 0.2 * empty  # and it does clear a good part of the empty boxes (scattered voxels: few)


def test_a_voxel_scene_is_decided_without_building_fcls_scene_and_agrees_with_fcl(forearm_box):
    """A perceived scene (one voxel occupancy and the floor) never reaches FCL's scene broadphase: it is not
    even built; the reference checker (every state to FCL) builds it and gives the same verdicts."""
    r = robot()
    pts = trimesh.creation.box((0.3, 0.3, 0.3)).sample(4000) + link_points(EXTENDED, 5).mean(0)
    vs = 0.03
    centres = np.unique(np.floor(pts / vs).astype(np.int64), axis=0) * vs + vs / 2
    scene = Scene((VoxelOccupancy(centres, vs),), floor_z=-0.9)
    fast = CollisionChecker(r, scene)
    exact = CollisionChecker(r, scene, fast=False)
    qs = np.concatenate([EXTENDED + np.random.default_rng(12).normal(scale=0.25, size=(300, 7)), FOLDED[None]])
    qs = np.clip(qs, r.joint_limits[:, 0], r.joint_limits[:, 1])
    got = fast.check(qs)
    np.testing.assert_array_equal(got, exact.check(qs))
    assert 0 < got.sum() < len(got)
    assert fast._manager is None and exact._manager is not None


def test_checkers_at_the_same_fixed_joints_share_the_robot_part_and_agree(forearm_box):
    from service.robot import RobotState

    r = robot()
    scene = Scene((forearm_box,), floor_z=-0.9)
    a = CollisionChecker(r, scene, state=RobotState(EXTENDED))
    b = CollisionChecker(r, scene, state=RobotState(FOLDED))  # only the right arm differs
    other = RobotState(EXTENDED, left=np.asarray(RobotState(EXTENDED).left) + 0.3)
    c = CollisionChecker(r, scene, state=other)
    assert a._packed is b._packed and a._packed is not c._packed
    assert a._links[0] is not b._links[0]  # each checker moves its own FCL bodies
    with pytest.raises(ValueError):
        a._packed["sc"][0, 0] = 1.0  # shared: read-only
    qs = np.clip(EXTENDED + np.random.default_rng(13).normal(scale=0.3, size=(400, 7)),
                 r.joint_limits[:, 0], r.joint_limits[:, 1])
    got = a.check(qs)
    np.testing.assert_array_equal(got, b.check(qs))
    np.testing.assert_array_equal(got, CollisionChecker(r, scene, state=RobotState(EXTENDED), fast=False).check(qs))
    np.testing.assert_array_equal(c.check(qs), CollisionChecker(r, scene, state=other, fast=False).check(qs))
    assert 0 < got.sum() < len(got)


def test_checkers_at_other_left_arm_states_share_the_arm_and_pose_the_rest_anew():
    """The arm's packed part depends on the right gripper's opening only: checkers for another left arm or head
    reuse it (not a copy: a request with its own left arm paid ~50 ms to rebuild it), while the fixed bodies are
    posed at each state; another opening repacks the fingers (their triangles ride on the wrist there) and
    keeps the links' triangles as they were."""
    from service.robot import LEFT_ARM_REST, RobotState

    r = robot()
    rest = np.asarray(LEFT_ARM_REST, float)
    a = CollisionChecker(r, None, state=RobotState(np.zeros(7), left=rest, right_gripper=0.01))
    b = CollisionChecker(r, None, state=RobotState(np.zeros(7), left=rest + 0.3, head_pan=0.5, right_gripper=0.01))
    c = CollisionChecker(r, None, state=RobotState(np.zeros(7), left=rest, right_gripper=0.015))
    assert a._packed["tris"] is b._packed["tris"] and a._packed["sc"] is b._packed["sc"]
    assert not np.array_equal(a._packed["winv"], b._packed["winv"])
    links = a._packed["toff"][a._packed["coff"][a._packed["boff"][7]]]  # where the fingers' triangle refs start
    n_link_tris = int(a._packed["tidx"][:links].max()) + 1
    np.testing.assert_array_equal(c._packed["tris"][:n_link_tris], a._packed["tris"][:n_link_tris])
    assert not np.array_equal(c._packed["tris"][n_link_tris:], a._packed["tris"][n_link_tris:])
    # and the verdicts follow each checker's own state: the left arm moved into the right arm's way is seen
    q = r.sample_uniform(np.random.default_rng(3), 400)
    assert (a.check(q) == CollisionChecker(r, None, state=RobotState(np.zeros(7), left=rest, right_gripper=0.01),
                                           fast=False).check(q)).all()
    assert (b.check(q) == CollisionChecker(r, None, state=RobotState(np.zeros(7), left=rest + 0.3, head_pan=0.5,
                                                                     right_gripper=0.01), fast=False).check(q)).all()


def test_a_perceived_scene_checker_makes_no_fcl_objects_and_a_mesh_scene_one_does():
    """The compiled tests decide a voxel scene alone: its checker never makes its FCL bodies (which would build
    the robot meshes' BVHs, ~225 MB for all of them); a check that needs FCL (fast=False) makes them then."""
    r = robot()
    rng = np.random.default_rng(4)
    centres = np.array([0.75, -0.45, 0.1]) + rng.uniform(-0.15, 0.15, (400, 3))
    scene = Scene((VoxelOccupancy(centres, 0.03),), floor_z=-0.9)
    fast = CollisionChecker(r, scene)
    qs = r.sample_uniform(rng, 300)
    verdict = fast.check(qs)
    assert fast.stats.fcl_calls == 0 and "_links" not in vars(fast) and "_world_objects" not in vars(fast)
    exact = CollisionChecker(r, scene, fast=False)
    np.testing.assert_array_equal(exact.check(qs[:40]), verdict[:40])  # FCL on the meshes, built on demand
    assert exact.stats.fcl_calls > 0 and "_links" in vars(exact)


def test_prepare_exact_builds_the_arms_bvhs_and_the_scene_broadphase_before_any_check():
    """A problem file's scene of primitives sends some states to FCL: ``prepare_exact`` builds what those
    first FCL tests would otherwise build inside the plan's time (the CLI's 1 s plan once timed out on it), so
    the checks that follow build no arm BVH and no broadphase, and their verdicts are FCL's."""
    from service.collision import robot_geometry
    from service.scene import Capsule, Sphere, translation

    r = robot()
    scene = Scene((Capsule(0.2, 1.15, translation((0.8, -0.85, -0.1))), Sphere(0.12, translation((0.8, -0.85, 0.6)))),
                  floor_z=-0.9)
    checker = CollisionChecker(r, scene)
    checker.prepare_exact()
    assert "_links" in vars(checker) and checker._manager is not None  # its FCL bodies and the broadphase
    assert set(checker._arm_keys) <= set(robot_geometry(r).bvh._built)  # on the robot's BVHs, built
    links, manager = checker._links, checker._manager
    qs = r.sample_uniform(np.random.default_rng(21), 300)
    got = checker.check(qs)
    assert checker.stats.exact_states > 0  # FCL did decide some of them, with what was built before
    assert checker._links is links and checker._manager is manager
    np.testing.assert_array_equal(got, CollisionChecker(r, scene, fast=False).check(qs))


# ----------------------------------------------------------------------------- threads


def _trimmed_voxels_and_floor(rng):
    scene, dist = _trimmed_voxel_scene(rng)
    floor = -0.35
    return Scene(scene.obstacles, floor_z=floor), lambda p: np.minimum(dist(p), p[:, 2] - floor)


@pytest.mark.parametrize("make", [_voxel_scene, _trimmed_voxels_and_floor], ids=["voxels", "trimmed-voxels-floor"])
def test_threaded_checks_equal_one_threads_in_every_flag_pose_and_count(make):
    """States near obstacles and random ones (pairs flagged and resolved), whole batches and motion checks that
    stop at the first contact: with 2 and 3 threads sharing the states every need flag, contact, pose and
    count is one thread's, and a motion check's prefix ends at the same state."""
    from service.collision import threads_available

    if not threads_available():
        pytest.skip("numba has no thread-safe threading layer here")
    rng = np.random.default_rng(7)
    scene, dist = make(rng)
    qs = np.ascontiguousarray(_near_states(rng, dist, n_near=1500, n_random=500))
    one = CollisionChecker(robot(), scene)
    many = {t: CollisionChecker(robot(), scene, threads=t) for t in (2, 3)}
    base = one._flags(qs)
    assert 0 < base[2].sum() < len(qs) and one.pair_counts[0] > 0  # contacts, and pairs the pair test decided
    for t, checker in many.items():
        got = checker._flags(qs)
        for a, b in zip(base[:3], got[:3]):
            assert np.array_equal(a, b), t
        assert got[3:] == base[3:]
        assert np.array_equal(checker.check(qs), one.check(qs))
        assert checker.pair_counts[0] > 0
    # motion-check batches (stop at the first contact in order), of every length up to 24
    stops = 0
    for s in range(0, 1200, 5):
        chunk = qs[s : s + 1 + s % 24]
        ref = [np.array(x, copy=True) if isinstance(x, np.ndarray) else x
               for x in one._flags(chunk, stop_on_hit=True)]
        stops += len(ref[1]) < len(chunk)
        for checker in many.values():
            got = checker._flags(chunk, stop_on_hit=True)
            assert len(got[1]) == len(ref[1])
            for a, b in zip(ref[:3], got[:3]):
                assert np.array_equal(a, b)
            assert got[3:] == tuple(ref[3:])
    assert stops > 20  # many chunks ended early at a contact


def test_threaded_rrt_connect_plans_collision_free_paths():
    """The compiled RRT-Connect loop with its motion checks on two threads: each path's every state is free
    by a one-thread checker on the same scene, densely."""
    from service.collision import threads_available
    from service.rrt_connect import rrt_connect
    from service.sampler import ExemplarSampler, SamplerSettings

    if not threads_available():
        pytest.skip("numba has no thread-safe threading layer here")
    rng = np.random.default_rng(3)
    scene, _ = _voxel_scene(rng)
    one = CollisionChecker(robot(), scene)
    two = CollisionChecker(robot(), scene, threads=2)
    ends = free_states(rng, 40)
    ends = ends[one.check(ends)]
    solved = 0
    for k in range(0, 10, 2):
        start, goal = ends[k], ends[k + 1]
        sampler = ExemplarSampler(None, two.robot.joint_limits, two.is_valid, SamplerSettings(),
                                  np.random.default_rng(k), goal=goal, check_many=two.check)
        path = rrt_connect(start, goal, two, sampler, 0.6, 2.0, 0.02)
        if path is None:
            continue
        solved += 1
        assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
        assert one.path_valid(path, 0.02)
    assert solved >= 3


@pytest.mark.parametrize("preset", [None, "500"])
def test_openmp_idle_threads_spin_briefly_unless_the_environment_says(preset):
    """GNU OpenMP reads GOMP_SPINCOUNT when numba's OpenMP layer loads: threads_available() sets the service's
    short spin (idle checking threads give their core back to the next request's perception within ~0.2 ms)
    before that, and keeps a value the environment sets."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    if preset is not None:
        env["GOMP_SPINCOUNT"] = preset
    code = ("import os; from service.collision import GOMP_SPINCOUNT, threads_available; "
            "assert 'GOMP_SPINCOUNT' not in os.environ or os.environ['GOMP_SPINCOUNT'] == '500'; "
            "threads_available(); print(os.environ.get('GOMP_SPINCOUNT'), GOMP_SPINCOUNT)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr
    value, default = out.stdout.split()
    assert value == (preset or default) and int(default) <= 30_000


@pytest.mark.parametrize("threads", [0, 9, 1.5, "2", True])
def test_checker_threads_out_of_range_raise(threads):
    with pytest.raises(ValueError, match="threads"):
        CollisionChecker(robot(), Scene(), threads=threads)


def test_checker_threads_are_fixed_at_construction():
    checker = CollisionChecker(robot(), Scene(), threads=2)
    with pytest.raises(AttributeError):
        checker.threads = 4  # the pair test's scratch has a row per thread


def test_a_benchmark_run_in_process_after_threaded_checks_leaves_numba_working(monkeypatch):
    """benchmarks._common.single_core in a process whose numba threads already run (a test calling a
    benchmark's main): numba keeps its pool, and a kernel compiled afterwards still compiles and runs."""
    from numba import njit

    from benchmarks._common import single_core
    from service.collision import threads_available

    if not threads_available():
        pytest.skip("numba has no thread-safe threading layer here")
    scene, _ = _voxel_scene(np.random.default_rng(4))
    CollisionChecker(robot(), scene, threads=2).check(robot().sample_uniform(np.random.default_rng(4), 64))
    for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    single_core(pin=False)

    @njit
    def fresh(x):  # a new compile re-reads numba's environment
        return x + 1

    assert fresh(1) == 2
