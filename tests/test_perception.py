"""service.perception with rendered RealSense-like frames: occupancy where obstacles are, the hidden back,
the image-space self-filter (and the radius fallback), unknown space behind the robot, REP 118 depth
encodings, the floor, typed errors for bad frames; service.selfmask's rasteriser against embree.

Frames come from trainer.render (embree ray casting of the robot's meshes and the world), collisions
from the real CollisionChecker (FCL)."""

from __future__ import annotations

import fcl
import numpy as np
import pytest

from service import selfmask
from service.camera import DEFAULT_CAMERA, Camera, look_at, realsense_d435
from service.collision import CollisionChecker
from service.perception import (BadFrame, PerceptionResult, PerceptionSettings, _distance_to_bodies, _robot_bodies,
                                carve_state, depth_to_metres, perceive, render_robot)
from service.robot import FLOOR_Z, LEFT_ARM_REST, InvalidRobotState, RobotState
from service.scene import Box, Scene, VoxelOccupancy, translation
from trainer.render import render_depth_only
from trainer.worlds import World

from .engine_helpers import empty_checker, fcl_mesh_object, free_states, link_points, robot

SMALL = realsense_d435(320, 240, DEFAULT_CAMERA.pose)  # same pose, quarter the pixels
FOLDED = np.array([0.0, -1.2, 0.0, 2.5, 0.0, -1.0, 0.0])  # the arm up and back, clear of the workspace
# A 0.3 m cube between the training camera and the robot, within the arm's reach.
CUBE_CENTRE = np.array([0.95, -0.6, 0.0])
CUBE = Box((0.3, 0.3, 0.3), translation(CUBE_CENTRE))
VOXEL_DIAG = 0.03 * np.sqrt(3.0)
# The arm stretched out towards the training camera (elbow ~3.2 m from it), and one with the forearm hanging down.
REACHING = np.array([0.0, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])
HANGING = np.array([0.3, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0])
RES = 0.005  # motion-check resolution (rad)


def _voxel_cover(occ, points) -> np.ndarray:
    """(N,) True where a point lies inside some occupied voxel cube."""
    from scipy.spatial import cKDTree

    if len(occ) == 0:
        return np.zeros(len(points), bool)
    return cKDTree(occ.centers).query(points, p=np.inf)[0] <= occ.voxel_size / 2


def _states_touching(scene_true: Scene, n: int, rng, *, avoid: Scene | None = None, near=None) -> np.ndarray:
    """Up to n random states that collide with ``scene_true``, are free without it, and free of ``avoid``."""
    r = robot()
    hit = CollisionChecker(r, scene_true)
    clear = CollisionChecker(r, avoid) if avoid is not None else None
    empty = empty_checker()
    out = []
    for _ in range(40):
        qs = r.sample_uniform(rng, 20000)
        if near is not None:  # cheap pre-filter on body origins before collision checks
            p = r.fk(qs)[:, 3:, :3, 3]
            qs = qs[np.any(np.linalg.norm(p - near[0], axis=-1) < near[1], axis=1)]
        qs = qs[empty.check(qs)]
        qs = qs[~hit.check(qs)]
        if clear is not None and len(qs):
            qs = qs[clear.check(qs)]
        out.extend(qs)
        if len(out) >= n:
            break
    return np.array(out[:n])


def _robot_fcl(q) -> list:
    """FCL objects of every robot body at the right-arm state q (7,) (the rest at the defaults)."""
    return [fcl_mesh_object(m) for m in robot().body_meshes_at(RobotState.default(np.asarray(q, float))).values()]


def _gap(box: Box, objects: list) -> float:
    """Smallest distance between a box and a set of FCL objects (metres)."""
    b = fcl.CollisionObject(box.fcl_geometry(), fcl.Transform(box.pose[:3, :3], box.pose[:3, 3]))
    return min(fcl.distance(b, o, fcl.DistanceRequest(), fcl.DistanceResult()) for o in objects)


def _box_at_gap(centre_of, gap: float, size: float, objects: list) -> Box:
    """A cube of edge ``size`` at centre_of(t) with the t in [0, 1] m (bisection) that leaves ``gap`` to the robot."""
    lo, hi = 0.0, 1.0
    for _ in range(40):
        t = 0.5 * (lo + hi)
        if _gap(Box((size,) * 3, translation(centre_of(t))), objects) < gap:
            lo = t
        else:
            hi = t
    return Box((size,) * 3, translation(centre_of(hi)))


def _point_jacobian(q: np.ndarray, link: int, p_local=np.zeros(3), h: float = 1e-6) -> np.ndarray:
    """(3, 7) d(base-frame position of a point fixed on arm link ``link``)/dq, central differences."""
    r = robot()
    out = np.zeros((3, 7))
    for i in range(7):
        e = np.zeros(7)
        e[i] = h
        a, b = r.fk(q + e)[link], r.fk(q - e)[link]
        out[:, i] = ((a[:3, :3] @ p_local + a[:3, 3]) - (b[:3, :3] @ p_local + b[:3, 3])) / (2 * h)
    return out


def _seen(result: PerceptionResult) -> np.ndarray:
    """Centres of the voxels seen (not assumed hidden)."""
    return result.occupancy.centers[~result.hidden]


def _near_robot(centres: np.ndarray, q, bound: float = 0.1) -> int:
    """How many voxel centres lie within ``bound`` of the robot's surface at state q."""
    _, bodies = _robot_bodies(robot(), q)
    return int((_distance_to_bodies(bodies, centres, bound + 0.01) <= bound).sum())


def _behind_robot(centres: np.ndarray, q, camera: Camera, depth: float) -> np.ndarray:
    """(N,) True where a voxel (cube of 3 cm) lies within ``depth`` behind a rendered robot surface along the
    camera's view: some pixel of its projected footprint shows robot (the nearest surface, or the static
    bodies' own surface behind the arm) nearer than the cube, and the cube's near side is at most ``depth``
    behind that surface."""
    img = render_robot(robot(), q, camera)
    near = np.minimum(img.near, img.static_near)  # the same where the static bodies are in front
    near_static = img.static_near
    inv = np.linalg.inv(camera.pose)
    pc = centres @ inv[:3, :3].T + inv[:3, 3]
    u = camera.k[0, 0] * pc[:, 0] / pc[:, 2] + camera.k[0, 2]
    v = camera.k[1, 1] * pc[:, 1] / pc[:, 2] + camera.k[1, 2]
    rad = np.ceil(VOXEL_DIAG / 2 * camera.k[0, 0] / pc[:, 2]).astype(int) + 1
    out = np.zeros(len(centres), bool)
    for i in range(len(centres)):
        u0, u1 = max(int(u[i]) - rad[i], 0), min(int(u[i]) + rad[i] + 1, camera.width)
        v0, v1 = max(int(v[i]) - rad[i], 0), min(int(v[i]) + rad[i] + 1, camera.height)
        if u0 >= u1 or v0 >= v1:
            continue
        for zr in (near[v0:v1, u0:u1], near_static[v0:v1, u0:u1]):
            out[i] |= np.any((zr < pc[i, 2] + VOXEL_DIAG / 2) & (pc[i, 2] - VOXEL_DIAG <= zr + depth))
    return out


def _wholly_in_view(centres: np.ndarray, vs: float, camera: Camera, settings: PerceptionSettings) -> np.ndarray:
    """(N,) True where all 8 corners of a voxel project into the image within the depth range (pinhole, here)."""
    corners = centres[:, None, :] + (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, 8).T * vs / 2)
    inv = np.linalg.inv(camera.pose)
    pc = corners @ inv[:3, :3].T + inv[:3, 3]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.k[0, 0] * pc[..., 0] / z + camera.k[0, 2]
        v = camera.k[1, 1] * pc[..., 1] / z + camera.k[1, 2]
    ok = (z >= settings.min_range) & (z <= settings.max_range) & (u >= 0) & (u <= camera.width) & (v >= 0) \
        & (v <= camera.height)
    return ok.all(axis=1)


@pytest.fixture(scope="module")
def cube_frame():
    world = World(seed=0, obstacles=(CUBE,))
    return render_depth_only(world, robot(), FOLDED, DEFAULT_CAMERA)


@pytest.fixture(scope="module")
def cube_seen(cube_frame):
    return perceive(cube_frame, DEFAULT_CAMERA, robot(), FOLDED)


@pytest.fixture(scope="module")
def empty_world():
    return World(seed=0)


# ----------------------------------------------------------------------------- occupancy of a box


def test_box_occupancy_is_where_the_box_is_and_nowhere_else(cube_seen):
    """Every voxel is at the cube, in its shadow, or in the shadow of the robot itself."""
    occ = cube_seen.occupancy
    assert cube_seen.voxels_surface > 50 and cube_seen.voxels_shadow > 0
    settings = PerceptionSettings()
    d = CUBE.signed_distance(occ.centers)
    # the cube's top is > 1 m above the floor, so it may be a person (rule 5: the deep shadow)
    at_cube = d <= settings.tall_shadow_depth + VOXEL_DIAG
    robot_or_out = _behind_robot(occ.centers, FOLDED, DEFAULT_CAMERA, settings.shadow_depth + VOXEL_DIAG)
    robot_or_out |= ~_wholly_in_view(occ.centers, occ.voxel_size, DEFAULT_CAMERA, settings)  # rule 6b
    assert robot_or_out[~at_cube].all(), occ.centers[~at_cube & ~robot_or_out][:5]
    assert (~at_cube).sum() > 100  # the robot hides space too (rule 6), and it is there
    assert cube_seen.hidden[~at_cube].all()  # and none of it is "seen"
    # nothing nearer the camera than the cube's own extent towards it (its support in that direction),
    # except what the robot hides or the camera cannot see
    u = DEFAULT_CAMERA.pose[:3, 3] - CUBE_CENTRE
    u /= np.linalg.norm(u)
    own = at_cube & ~robot_or_out
    assert np.all((occ.centers[own] - CUBE_CENTRE) @ u <= 0.15 * np.abs(u).sum() + VOXEL_DIAG / 2)
    # the visible faces are covered
    front = CUBE_CENTRE + np.stack([np.full(200, 0.15 - 0.005), *np.random.default_rng(0).uniform(-0.14, 0.14, (2, 200))], 1)
    assert _voxel_cover(occ, front).mean() > 0.97


def test_box_occupancy_collides_where_the_box_is_and_not_elsewhere(cube_frame, cube_seen):
    r = robot()
    rng = np.random.default_rng(5)
    perceived = CollisionChecker(r, cube_seen.scene())
    touching = _states_touching(Scene((CUBE,)), 60, rng, near=(CUBE_CENTRE, 0.5))
    assert len(touching) >= 40
    assert not perceived.check(touching).any()  # each state touching the box collides with its occupancy
    # states clear of the box by more than the shadow are free against the occupancy, once the space
    # the robot hides and the out-of-view space within reach of the box (both tested on their own) are
    # left out of it (and the person-deep shadow: the cube's top is > 1 m above the floor, so it may be a
    # person; here it is held at 0.42 m, or no state in reach would be clear of it)
    inflate = 2 * (0.42 + VOXEL_DIAG)
    grown = Scene((Box(tuple(np.add(CUBE.size, inflate)), CUBE.pose),), floor_z=FLOOR_Z)
    far = free_states(rng, 400, CollisionChecker(r, grown))
    box_only = perceive(cube_frame, DEFAULT_CAMERA, r, FOLDED,
                        PerceptionSettings(robot_shadow="off", border_reach=0.0, tall_shadow_depth=0.42))
    assert CollisionChecker(r, box_only.scene()).check(far).all()
    assert perceived.check(far).mean() > 0.5


def test_a_forearm_held_a_metre_behind_a_persons_own_torso_is_occupied():
    """Rule 5 for person-sized clusters: a forearm (0.3 m bar) held 0.9 m behind the torso (a 1.7 m box standing
    on the floor, 2 m from the camera) is hidden by the torso itself. The default 1.25 m shadow, cast along
    pixel rays (rays from voxel centres fan out and leave holes a metre back), covers it; the old 0.42 m
    did not. The body model bounds it: space behind the torso farther than tall_shadow_reach (0.9 m) from
    every reading of the person (1.2 m straight behind the torso's centre) stays free."""
    from tests.test_trim import occupied

    eye = DEFAULT_CAMERA.pose[:3, 3]
    view = DEFAULT_CAMERA.pose[:3, 2]
    at = eye + 2.0 * view
    torso = Box((0.3, 0.4, 1.7), translation([at[0], at[1], FLOOR_Z + 0.85]))
    forearm = Box((0.08, 0.3, 0.08), translation(eye + 2.9 * view))
    frame = render_depth_only(World(seed=0, obstacles=(torso, forearm)), robot(), FOLDED, DEFAULT_CAMERA,
                              np.random.default_rng(4), noise=True)
    alone = render_depth_only(World(seed=0, obstacles=(forearm,)), robot(), FOLDED, DEFAULT_CAMERA)
    empty = render_depth_only(World(seed=0), robot(), FOLDED, DEFAULT_CAMERA)
    on_it = np.abs(alone - empty) > 0.01  # the forearm's pixels
    assert on_it.sum() > 50 and np.all(frame[on_it] < alone[on_it] - 0.5)  # the torso hides it all
    points = np.random.default_rng(5).uniform(-0.5, 0.5, (2000, 3)) * forearm.size + forearm.pose[:3, 3]
    seen = perceive(frame, DEFAULT_CAMERA, robot(), FOLDED)
    assert occupied(seen.occupancy, points).all()
    shallow = perceive(frame, DEFAULT_CAMERA, robot(), FOLDED, PerceptionSettings(tall_shadow_depth=0.42))
    assert (~occupied(shallow.occupancy, points)).mean() > 0.5
    far = (eye + (2.0 - 0.15 + 1.2) * view)[None]  # 1.2 m behind the torso's front face, on its centre ray
    assert not occupied(seen.occupancy, far).any(), "the deep shadow ignored the body model's reach"
    unbounded = perceive(frame, DEFAULT_CAMERA, robot(), FOLDED, PerceptionSettings(tall_shadow_reach=3.0))
    assert occupied(unbounded.occupancy, far).all()


def test_state_touching_the_unseen_back_of_a_deep_box_is_in_collision(cube_frame, cube_seen):
    """The cube is 0.3 m deep and seen from the front; the arm touches only its hidden back."""
    r = robot()
    back_slab = Box((0.02, 0.26, 0.26), translation(CUBE_CENTRE + [-0.15 + 0.01, 0.0, 0.0]))
    front_part = Box((0.26, 0.32, 0.32), translation(CUBE_CENTRE + [0.02, 0.0, 0.0]))  # all but the back 4 cm
    states = _states_touching(Scene((back_slab,)), 40, np.random.default_rng(8), avoid=Scene((front_part,)),
                              near=(CUBE_CENTRE + [-0.25, 0.0, 0.0], 0.3))
    assert len(states) >= 20
    perceived = CollisionChecker(r, cube_seen.scene())
    assert not perceived.check(states).any()
    # the test has teeth: with surface-only occupancy many of these states look free
    surface_only = perceive(cube_frame, DEFAULT_CAMERA, r, FOLDED, PerceptionSettings(
        shadow_depth=1e-6, tall_shadow_depth=1e-6, robot_shadow="off", out_of_view="free", support=False))
    assert surface_only.voxels_shadow == 0
    assert CollisionChecker(r, surface_only.scene()).check(states).mean() > 0.3


def test_hidden_volume_behind_visible_faces_is_fully_occupied(cube_seen):
    """Space inside the cube up to 0.25 m behind the visible surface (shadow_depth is 0.32) is occupied.

    Points within 2 cm of the cube's faces are left out (voxel discretisation there is either way).
    """
    rng = np.random.default_rng(2)
    eye = DEFAULT_CAMERA.pose[:3, 3]
    p = CUBE_CENTRE + rng.uniform(-0.13, 0.13, (30000, 3))
    ray = p - eye
    dist = np.linalg.norm(ray, axis=1)
    ray /= dist[:, None]
    lo, hi = CUBE_CENTRE - 0.15, CUBE_CENTRE + 0.15
    t_in = np.minimum((lo - eye) / ray, (hi - eye) / ray).max(axis=1)  # where the camera ray enters the cube
    behind = dist - t_in
    sel = (behind > 0.03) & (behind < 0.25)
    covered = _voxel_cover(cube_seen.occupancy, p[sel])
    print(f"\nhidden cube volume (0.03-0.25 m behind the visible surface) occupied: {covered.mean():.4f}")
    assert covered.mean() >= 0.995, f"{(~covered).sum()} of {sel.sum()} hidden points are not occupied"


# ----------------------------------------------------------------------------- self-filter


def _camera_at(distance: float) -> Camera:
    """A 640x480 camera looking at the right arm's workspace from the front-right, ``distance`` m away."""
    target = np.array([0.55, -0.55, 0.25])
    u = np.array([1.0, -0.35, 0.45])
    return realsense_d435(640, 480, look_at(target + distance * u / np.linalg.norm(u), target))


@pytest.mark.parametrize("distance, self_filter", [(1.5, "image"), (3.0, "image"), (3.0, "radius")])
def test_self_filter_removes_the_robots_own_noisy_points(empty_world, distance, self_filter):
    """An empty workspace, the robot seen with sensor noise from 1.5 m and 3 m: the robot's own readings
    leave no voxel behind and the start state is free in what is perceived."""
    r = robot()
    camera = _camera_at(distance)
    settings = PerceptionSettings(self_filter=self_filter)
    states = free_states(np.random.default_rng(17), 6)
    valid, ghosts, ghosts_wrong_state = [], 0, 0
    for k, q in enumerate(states):
        depth = render_depth_only(empty_world, r, q, camera, np.random.default_rng(100 + k), noise=True)
        seen = perceive(depth, camera, r, q, settings)
        assert seen.points_self > 2000
        valid.append(CollisionChecker(r, seen.scene()).is_valid(q))
        ghosts += _near_robot(_seen(seen), q)
        # teeth: the filter removes the robot where it is: told the wrong state, it leaves ghosts
        wrong = np.clip(q + np.array([0.3, 0, 0, 0, 0, 0, 0]), *r.joint_limits.T)
        ghosts_wrong_state += _near_robot(_seen(perceive(depth, camera, r, wrong, settings)), q)
    print(f"\n{self_filter} at {distance} m: start valid {sum(valid)}/{len(valid)}; seen voxels within 10 cm of "
          f"the robot {ghosts} (told the wrong state: {ghosts_wrong_state})")
    assert all(valid), valid
    assert ghosts <= 2
    assert ghosts_wrong_state > 30


def test_image_filter_needs_its_noise_margin_at_3m(empty_world):
    """At 3 m (sigma ~2 cm) a depth band without the noise term leaves ghosts of the robot."""
    r = robot()
    camera = _camera_at(3.0)
    q = free_states(np.random.default_rng(17), 1)[0]
    depth = render_depth_only(empty_world, r, q, camera, np.random.default_rng(100), noise=True)
    assert _near_robot(_seen(perceive(depth, camera, r, q)), q) == 0
    assert _near_robot(_seen(perceive(depth, camera, r, q, PerceptionSettings(self_filter_sigmas=0.0))), q) > 20


def _beside_elbow(q: np.ndarray, joint: int, gap: float, size: float):
    """A cube ``gap`` from the robot next to the elbow along the direction the elbow moves when ``joint``
    turns (that direction taken away from the camera); the joint motion moving the elbow 1 m that way."""
    r = robot()
    elbow = r.fk(q)[3][:3, 3]
    j = _point_jacobian(q, 3)[:, joint]
    t = j / np.linalg.norm(j)
    dq = np.zeros(7)
    dq[joint] = 1.0 / np.linalg.norm(j)
    if t @ (elbow - DEFAULT_CAMERA.pose[:3, 3]) < 0:
        t, dq = -t, -dq
    return _box_at_gap(lambda s: elbow + t * s, gap, size, _robot_fcl(q)), dq


def test_box_3cm_beside_the_elbow_survives_the_self_filter_and_blocks_the_motion_towards_it():
    """A 10 cm box 3 cm from the elbow, 3.2 m from the camera (where the radius filter's margin is 8.6 cm):
    the image filter keeps it; moving the elbow 5 cm towards it is refused. Moving 5 cm away is free of the box
    (robot_shadow "fixed"); by default it is refused too, because the elbow's back then sweeps into space the
    arm itself hides next to the box, where the box may go on (rule 6)."""
    r = robot()
    q = REACHING
    box, dq = _beside_elbow(q, 1, 0.03, 0.10)  # right_s1: the elbow moves down, across the camera's view
    toward, away = q + 0.05 * dq, q - 0.05 * dq
    truth = CollisionChecker(r, Scene((box,)))
    assert abs(_gap(box, _robot_fcl(q)) - 0.03) < 1e-3
    assert truth.is_valid(q) and not truth.motion_valid(q, toward, RES) and truth.motion_valid(q, away, RES)
    depth = render_depth_only(World(seed=0, obstacles=(box,)), r, q, DEFAULT_CAMERA, np.random.default_rng(3),
                              noise=True)
    seen = perceive(depth, DEFAULT_CAMERA, r, q)
    at_box = (np.abs(box.signed_distance(_seen(seen))) < 0.03).sum()
    assert at_box >= 10, at_box
    perceived = CollisionChecker(r, seen.scene())
    assert perceived.is_valid(q)
    assert not perceived.motion_valid(q, toward, RES)
    fixed = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow="fixed"))
    assert CollisionChecker(r, fixed.scene()).motion_valid(q, away, RES)
    # it is the box that blocks it (not the space the arm hides)
    box_only = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow="off"))
    assert not CollisionChecker(r, box_only.scene()).motion_valid(q, toward, RES)
    # teeth: the 3-D filter deletes most of the box, and then the motion towards it looks free
    radius = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(self_filter="radius"))
    assert (np.abs(box.signed_distance(_seen(radius))) < 0.03).sum() <= at_box / 2
    assert CollisionChecker(r, radius.scene()).motion_valid(q, toward, RES)


@pytest.mark.parametrize("self_filter", ["image", "radius"])
def test_self_filter_keeps_an_obstacle_near_the_arm(empty_world, self_filter):
    r = robot()
    q = REACHING  # arm extended towards the camera
    wrist = link_points(q, 6).mean(0)
    box = Box((0.15, 0.15, 0.15), translation(wrist + [0.0, 0.0, -0.28]))  # ~12 cm below the hand
    world = World(seed=0, obstacles=(box,))
    assert CollisionChecker(r, Scene((box,))).is_valid(q)
    depth = render_depth_only(world, r, q, DEFAULT_CAMERA, np.random.default_rng(3), noise=True)
    seen = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(self_filter=self_filter))
    assert seen.stats["self_filter"] == self_filter
    at_box = np.abs(box.signed_distance(_seen(seen))) < 0.03
    assert at_box.sum() >= 15, at_box.sum()
    perceived = CollisionChecker(r, seen.scene())
    assert perceived.is_valid(q)
    touching = _states_touching(Scene((box,)), 30, np.random.default_rng(4), near=(box.pose[:3, 3], 0.4))
    assert len(touching) >= 15
    assert (~perceived.check(touching)).mean() >= 0.9


def _plate_before_forearm(q: np.ndarray):
    """(plate, depth frame): a plate 12 cm in front of the forearm at q towards the camera, and its render."""
    fore = link_points(q, 4).mean(0)
    to_cam = DEFAULT_CAMERA.pose[:3, 3] - fore
    to_cam /= np.linalg.norm(to_cam)
    plate = _box_at_gap(lambda s: fore + to_cam * s, 0.12, 0.05, _robot_fcl(q))
    depth = render_depth_only(World(seed=0, obstacles=(plate,)), robot(), q, DEFAULT_CAMERA,
                              np.random.default_rng(5), noise=True)
    return plate, depth


def test_obstacle_between_the_camera_and_the_arm_is_kept(empty_world):
    """A plate 12 cm in front of the forearm, inside its silhouette: in front of the robot, so an obstacle."""
    r, q = robot(), HANGING
    plate, depth = _plate_before_forearm(q)
    seen = perceive(depth, DEFAULT_CAMERA, r, q)
    assert (np.abs(plate.signed_distance(_seen(seen))) < 0.03).sum() >= 2
    # its pixels are inside the robot's silhouette: the filter looked at them and kept them
    near = render_robot(r, q, DEFAULT_CAMERA).near
    inv = np.linalg.inv(DEFAULT_CAMERA.pose)
    c = inv[:3, :3] @ plate.pose[:3, 3] + inv[:3, 3]
    u, v = (DEFAULT_CAMERA.k @ (c / c[2]))[:2].astype(int)
    assert np.isfinite(near[v, u]) and near[v, u] > c[2] + 0.1


@pytest.mark.parametrize("self_filter", ["image", "radius"])
def test_the_shadow_the_arm_stands_in_is_carved(empty_world, self_filter):
    """The plate 12 cm in front of the forearm hides the forearm: its shadow is occupied except where the arm
    itself is, in both self-filters, so the start stays valid and the carve says how much it freed."""
    r, q = robot(), HANGING
    plate, depth = _plate_before_forearm(q)
    seen = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(self_filter=self_filter))
    assert seen.stats["voxels_carved"] > 0
    assert CollisionChecker(r, seen.scene()).is_valid(q)


def test_reading_behind_the_rendered_robot_is_an_obstacle(empty_world):
    """Inside the silhouette, a reading farther than the robot's farthest surface contradicts the model; it
    is kept (conservative). The same frame with the true depths leaves nothing."""
    r = robot()
    q = REACHING
    depth = render_depth_only(empty_world, r, q, SMALL)  # noise-free: the exact rendered depths
    assert len(_seen(perceive(depth, SMALL, r, q))) == 0
    img = render_robot(r, q, SMALL)
    thickness = np.where(np.isfinite(img.near), img.far - np.where(np.isfinite(img.near), img.near, 0.0), np.inf)
    arm = (thickness < 0.2) & (depth > 0)  # robot pixels with no other robot body far behind
    assert arm.sum() > 500
    pushed = depth.copy()
    pushed[arm] = img.far[arm] + 0.25
    seen = perceive(pushed, SMALL, r, q)
    assert len(_seen(seen)) > 20
    assert _near_robot(_seen(seen), q, 0.4) == len(_seen(seen))  # all of them behind the arm, 25 cm out


def _behind_the_forearm(q: np.ndarray, gap: float, size):
    """A box on the camera ray through the forearm's centre, ``gap`` behind the robot, and the joint motion
    moving the forearm's centre 0.2 m along that ray, away from the camera."""
    r = robot()
    fore = link_points(q, 4).mean(0)
    ray = fore - DEFAULT_CAMERA.pose[:3, 3]
    ray /= np.linalg.norm(ray)
    box = Box(tuple(size), _box_at_gap(lambda s: fore + ray * s, gap, min(size), _robot_fcl(q)).pose)
    pose = r.fk(q)[4]
    jac = _point_jacobian(q, 4, pose[:3, :3].T @ (fore - pose[:3, 3]))
    dq = np.linalg.pinv(jac, rtol=1e-6) @ ray
    return box, q + dq * 0.2 / np.linalg.norm(jac @ dq)


def _hidden_by_robot(points: np.ndarray, q, camera: Camera) -> np.ndarray:
    """(N,) True where the robot at q is nearer the camera than the point, along the point's pixel."""
    near = render_robot(robot(), q, camera).near
    inv = np.linalg.inv(camera.pose)
    pc = points @ inv[:3, :3].T + inv[:3, 3]
    u = np.clip((camera.k[0, 0] * pc[:, 0] / pc[:, 2] + camera.k[0, 2]).astype(int), 0, camera.width - 1)
    v = np.clip((camera.k[1, 1] * pc[:, 1] / pc[:, 2] + camera.k[1, 2]).astype(int), 0, camera.height - 1)
    return near[v, u] < pc[:, 2]


def test_object_partly_hidden_behind_the_forearm_is_occupied_and_not_crossed():
    """A 40 cm wide box 10 cm behind the forearm, its middle hidden by it: the surface seen beside the arm is
    continued behind it (robot_shadow "extend", the default), so the hidden part is occupied and moving the
    forearm back into it is refused."""
    r = robot()
    q = HANGING
    box, into = _behind_the_forearm(q, 0.10, (0.06, 0.40, 0.16))
    truth = CollisionChecker(r, Scene((box,)))
    assert truth.is_valid(q) and not truth.motion_valid(q, into, RES)
    depth = render_depth_only(World(seed=0, obstacles=(box,)), r, q, DEFAULT_CAMERA, np.random.default_rng(6),
                              noise=True)
    p = box.pose[:3, 3] + np.random.default_rng(0).uniform(-0.45, 0.45, (20000, 3)) * np.array(box.size)
    hidden = _hidden_by_robot(p, q, DEFAULT_CAMERA)  # the part of the box the robot hides from the camera
    assert 2000 < hidden.sum() < 0.8 * len(p)
    seen = perceive(depth, DEFAULT_CAMERA, r, q)
    assert _voxel_cover(seen.occupancy, p[hidden]).mean() > 0.95
    perceived = CollisionChecker(r, seen.scene())
    assert perceived.is_valid(q)
    assert not perceived.motion_valid(q, into, RES)
    # teeth: with shadows behind the static bodies only, the hidden part is mostly not occupied
    fixed = perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow="fixed"))
    assert _voxel_cover(fixed.occupancy, p[hidden]).mean() < 0.5


def test_object_hidden_entirely_behind_the_forearm_is_not_crossed_with_the_plain_shadow_rule():
    """A 6 cm box hidden behind the forearm (no pixel of it in view): with robot_shadow="all" (the plain shadow
    rule behind the arm too) moving the forearm back into it is refused. The default ("extend") has nothing
    seen to continue, so it does not see the box: the documented limit of that rule."""
    r = robot()
    q = HANGING
    box, into = _behind_the_forearm(q, 0.07, (0.06, 0.06, 0.06))
    from trainer.render import LABEL_OBSTACLE, render_rgbd
    frame = render_rgbd(World(seed=0, obstacles=(box,)), r, q, DEFAULT_CAMERA, np.random.default_rng(6))
    assert (frame.labels == LABEL_OBSTACLE).sum() == 0  # the camera does not see the box at all
    truth = CollisionChecker(r, Scene((box,)))
    assert truth.is_valid(q) and not truth.motion_valid(q, into, RES)
    seen = perceive(frame.depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow="all"))
    perceived = CollisionChecker(r, seen.scene())
    assert perceived.is_valid(q)
    assert not perceived.motion_valid(q, into, RES)
    assert seen.stats["voxels_robot_shadow"] > 100
    # without the arm's own shadow the hidden box is simply not there
    for scope in ("extend", "off"):
        blind = perceive(frame.depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow=scope))
        assert CollisionChecker(r, blind.scene()).motion_valid(q, into, RES), scope


def test_the_arms_own_shadow_blocks_its_way_out(empty_world):
    """In an empty workspace: with "extend" (the default), "fixed" and "off" every 0.15 rad move from the start
    is free; with "all" the arm hides its own way out and most moves are refused."""
    r = robot()
    q = HANGING
    depth = render_depth_only(empty_world, r, q, DEFAULT_CAMERA, np.random.default_rng(7), noise=True)
    scopes = ("extend", "all", "fixed", "off")
    results = {s: perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(robot_shadow=s, out_of_view="free"))
               for s in scopes}  # the arm's own shadow alone (space out of view is measured apart)
    n = {s: len(res.occupancy) for s, res in results.items()}
    assert n["all"] > n["extend"] >= n["fixed"] > n["off"] == 0
    assert n["extend"] - n["fixed"] < 0.01 * n["fixed"]  # next to nothing seen beside the arm to continue
    dirs = np.random.default_rng(8).normal(size=(24, 7))
    dirs *= 0.15 / np.abs(dirs).max(axis=1, keepdims=True)
    empty = empty_checker()
    moves = [q + d for d in dirs if empty.motion_valid(q, q + d, RES)]
    assert len(moves) >= 12
    free = {s: np.mean([CollisionChecker(r, res.scene()).motion_valid(q, m, RES) for m in moves])
            for s, res in results.items()}
    print(f"\n0.15 rad moves from the start valid: {free}")
    assert free["extend"] == free["fixed"] == free["off"] == 1.0
    assert free["all"] < 0.5


def test_perceive_takes_the_full_robot_state(empty_world):
    """The start state's left arm is part of the silhouette: a RobotState with the left arm elsewhere than in
    the frame leaves the real left arm in view as an obstacle; (7,) and RobotState.default agree."""
    r = robot()
    q = REACHING
    depth = render_depth_only(empty_world, r, q, SMALL, np.random.default_rng(9), noise=True)  # left arm at rest
    plain = perceive(depth, SMALL, r, q)
    same = perceive(depth, SMALL, r, RobotState.default(q))
    np.testing.assert_array_equal(plain.occupancy.centers, same.occupancy.centers)
    assert len(_seen(plain)) == 0
    other = RobotState(arm=q, left=np.array(LEFT_ARM_REST) + [0.6, 0.3, 0.0, -0.5, 0.0, 0.0, 0.0])
    moved = perceive(depth, SMALL, r, other)
    assert len(_seen(moved)) > 20
    with pytest.raises(InvalidRobotState):
        perceive(depth, SMALL, r, RobotState(arm=np.full(7, np.nan)))


# ----------------------------------------------------------------------------- the rasteriser


def test_rasteriser_covers_exactly_the_pixel_centres_inside_a_triangle():
    """A square facing the camera with edges at image x = 10.25 / 20.75, y = 5.25 / 9.75: pixel u is covered
    when its centre u + 0.5 is inside (u = 10..20, v = 5..9), at exactly the square's depth."""
    cam = realsense_d435(64, 48, np.eye(4))
    k = cam.k

    def at(x, y, z):  # image point (x, y) at depth z -> camera = base frame point
        return [(x - k[0, 2]) / k[0, 0] * z, (y - k[1, 2]) / k[1, 1] * z, z]

    z = 2.0
    a, b, c, d = at(10.25, 5.25, z), at(20.75, 5.25, z), at(20.75, 9.75, z), at(10.25, 9.75, z)
    depth = selfmask.render_depth(np.array([[a, b, c], [a, c, d]]), cam)
    expect = np.zeros((48, 64), bool)
    expect[5:10, 10:21] = True
    np.testing.assert_array_equal(np.isfinite(depth), expect)
    np.testing.assert_allclose(depth[expect], z, rtol=1e-6)
    # a tilted plane: depth at every pixel centre is the ray-plane intersection (perspective-correct)
    tri = np.array([at(2.0, 2.0, 1.0), at(60.0, 2.0, 3.0), at(2.0, 46.0, 1.5)])
    depth = selfmask.render_depth(tri[None], cam)
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    vv, uu = np.nonzero(np.isfinite(depth))
    assert len(vv) > 500
    rays = np.stack([(uu + 0.5 - k[0, 2]) / k[0, 0], (vv + 0.5 - k[1, 2]) / k[1, 1], np.ones(len(uu))], 1)
    np.testing.assert_allclose(depth[vv, uu], (tri[0] @ n) / (rays @ n), rtol=1e-5)


def test_rasteriser_matches_embree_on_the_robot():
    """The robot's meshes drawn by the z-buffer and by embree ray casting (one ray per pixel centre):
    the same silhouette and the same depth."""
    import trimesh

    r = robot()
    cam = DEFAULT_CAMERA
    mesh = trimesh.util.concatenate(list(r.body_meshes_at(RobotState.default(HANGING)).values()))
    mine = selfmask.render_depth(np.asarray(mesh.triangles), cam)
    assert trimesh.ray.has_embree
    rays = cam.ray_directions().reshape(-1, 3) @ cam.pose[:3, :3].T
    origins = np.broadcast_to(cam.pose[:3, 3], rays.shape)
    hits, ray_idx, _ = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh).intersects_location(
        origins, rays, multiple_hits=False)
    theirs = np.full(cam.height * cam.width, np.inf)
    theirs[ray_idx] = (hits - cam.pose[:3, 3]) @ cam.pose[:3, 2]
    theirs = theirs.reshape(cam.height, cam.width)
    ours, seen = np.isfinite(mine), np.isfinite(theirs)
    assert seen.sum() > 10000
    assert (ours ^ seen).sum() <= 0.002 * seen.sum()  # a few edge pixels (embree works in float32)
    both = ours & seen
    err = np.abs(mine[both] - theirs[both])
    assert np.median(err) < 1e-4 and np.mean(err < 1e-3) > 0.998


@pytest.mark.parametrize("scale", [2, 3])
def test_rendering_at_a_fraction_of_the_image_is_conservative(scale):
    """At 1/scale of the resolution (conservative rasterisation) every pixel the full-resolution silhouette
    covers is still inside the silhouette, and its exact depth inside the depth band."""
    r = robot()
    q = REACHING
    full = render_robot(r, q, DEFAULT_CAMERA)
    low = render_robot(r, q, DEFAULT_CAMERA, PerceptionSettings(image_filter_scale=scale))
    assert low.near.shape == (-(-480 // scale), -(-640 // scale))
    z = np.where(np.isfinite(full.near), full.near, np.nan)
    for img, s in ((full, 1), (low, scale)):
        robot_px, own, zsurf = selfmask.classify(img.near, img.far, s, 0, z[::2, ::2], 2, 0.0, 0.0, 0.0)
        inside = np.isfinite(z[::2, ::2]).reshape(-1)
        assert np.isfinite(zsurf[inside]).all()
        assert robot_px[inside].all() and own[inside].all()  # even with no depth margin at all
    # and the fraction's silhouette is not much bigger than the robot
    _, own, _ = selfmask.classify(low.near, low.far, scale, 0, np.full((240, 320), np.nan), 2, 0.0, 0.0, 0.0)
    assert own.sum() < 1.5 * np.isfinite(full.near[::2, ::2]).sum()


def test_static_bodies_are_rendered_once_per_camera():
    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    static = [np.asarray(b.mesh.triangles) for b in bodies if not b.moving]
    moving = [np.asarray(b.mesh.triangles) for b in bodies if b.moving]
    raster = selfmask.RobotRaster(static, moving)
    sp = np.stack([b.pose for b in bodies if not b.moving])
    mp = np.stack([b.pose for b in bodies if b.moving])
    first = raster.render(sp, mp, SMALL)
    again = raster.render(sp, mp, SMALL)
    assert not first.static_cached and again.static_cached
    np.testing.assert_array_equal(first.near, again.near)
    other = raster.render(sp, mp, realsense_d435(320, 240, look_at(np.array([2.5, -2.0, 1.0]), np.zeros(3))))
    assert not other.static_cached
    # the same as drawing every body in one go
    whole = selfmask.BodyRaster(static + moving).render(np.concatenate([sp, mp]), SMALL)
    np.testing.assert_array_equal(first.near, whole)


# ----------------------------------------------------------------------------- encodings, floor


def test_uint16_millimetres_and_float32_metres_give_the_same_occupancy():
    world = World(seed=0, obstacles=(CUBE,))
    depth = render_depth_only(world, robot(), FOLDED, SMALL, np.random.default_rng(0), noise=True)
    mm = np.round(depth * 1000.0).astype(np.uint16)  # 0 stays 0 = no reading
    metres = mm.astype(np.float32) / np.float32(1000.0)
    metres[mm == 0] = np.nan  # REP 118 float: NaN = no reading
    a = perceive(mm, SMALL, robot(), FOLDED)
    b = perceive(metres, SMALL, robot(), FOLDED)
    assert len(a.occupancy) > 50
    np.testing.assert_array_equal(a.occupancy.centers, b.occupancy.centers)
    assert a.points_valid == b.points_valid
    # and the unrounded float frame gives (almost) the same voxels
    c = perceive(depth, SMALL, robot(), FOLDED)
    sa = {tuple(x) for x in np.round(a.occupancy.centers, 4)}
    sc = {tuple(x) for x in np.round(c.occupancy.centers, 4)}
    assert len(sa & sc) / len(sa | sc) > 0.95


def test_depth_to_metres_rep118():
    mm = np.array([[0, 1000], [2500, 65535]], np.uint16)
    np.testing.assert_allclose(depth_to_metres(mm), [[np.nan, 1.0], [2.5, 65.535]], rtol=1e-6)
    m = np.array([[0.0, np.nan], [1.5, -1.0]], np.float32)
    out = depth_to_metres(m)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(out), [[True, True], [False, True]])


def test_floor_readings_do_not_create_voxels(empty_world):
    r = robot()
    depth = render_depth_only(empty_world, r, FOLDED, SMALL, np.random.default_rng(1), noise=True)
    seen = perceive(depth, SMALL, r, FOLDED)
    assert seen.points_valid > 1000
    assert seen.floor_z == FLOOR_Z and seen.scene().floor_z == FLOOR_Z
    low = _seen(seen)[:, 2] < FLOOR_Z + 0.15
    assert low.sum() == 0, _seen(seen)[low][:5]
    # without the known floor, the same readings would become voxels
    raw = perceive(depth, SMALL, r, FOLDED, PerceptionSettings(floor_z=None))
    assert (_seen(raw)[:, 2] < FLOOR_Z + 0.15).sum() > 50


# ----------------------------------------------------------------------------- bad frames

H, W = SMALL.height, SMALL.width


@pytest.mark.parametrize(
    "depth",
    [
        np.full((H - 1, W), 2.0, np.float32),
        np.full((W, H), 2.0, np.float32),
        np.full((480, 640), 2.0, np.float32),
    ],
    ids=["one-row-short", "transposed", "full-size"],
)
def test_wrong_size_raises_bad_frame(depth):
    with pytest.raises(BadFrame, match="camera"):
        perceive(depth, SMALL, robot(), FOLDED)


@pytest.mark.parametrize("dtype", [np.int32, np.uint8, np.float16, np.int64, bool])
def test_wrong_dtype_raises_bad_frame(dtype):
    with pytest.raises(BadFrame, match="dtype|uint16|float32"):
        perceive(np.ones((H, W), dtype), SMALL, robot(), FOLDED)


@pytest.mark.parametrize(
    "depth",
    [
        np.zeros((H, W), np.uint16),
        np.zeros((H, W), np.float32),
        np.full((H, W), np.nan, np.float32),
        np.full((H, W), np.inf, np.float32),
        np.full((H, W), -1.0, np.float32),
        np.full((H, W), 0.1, np.float32),  # nearer than min_range
        np.full((H, W), 60000, np.uint16),  # beyond max_range
    ],
    ids=["zero-mm", "zero-m", "nan", "inf", "negative", "too-near", "too-far"],
)
def test_no_valid_reading_raises_bad_frame(depth):
    with pytest.raises(BadFrame, match="no valid"):
        perceive(depth, SMALL, robot(), FOLDED)


@pytest.mark.parametrize("shape", [(H, W, 1), (H, W, 3), (H * W,), (1, H, W)])
def test_not_a_2d_image_raises_bad_frame(shape):
    with pytest.raises(BadFrame, match="2-D"):
        perceive(np.ones(shape, np.float32), SMALL, robot(), FOLDED)


def test_bad_start_state_raises_typed_error():
    depth = np.full((H, W), 2.0, np.float32)
    with pytest.raises(InvalidRobotState):
        perceive(depth, SMALL, robot(), np.zeros(6))
    with pytest.raises(InvalidRobotState):
        perceive(depth, SMALL, robot(), np.full(7, np.nan))


@pytest.mark.parametrize(
    "kwargs",
    [dict(voxel_size=0.0), dict(voxel_size=1.0), dict(min_range=2.0, max_range=1.0), dict(pixel_stride=0),
     dict(self_filter="mask"), dict(robot_shadow="yes"), dict(image_filter_dilate_px=-1),
     dict(image_filter_dilate_px=1.5), dict(image_filter_scale=0), dict(image_filter_base=-0.01),
     dict(image_filter_mesh_cell=0.5), dict(min_points=0), dict(min_points=2.5), dict(min_points=5000)],
)
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        PerceptionSettings(**kwargs)


def test_carve_state_frees_only_hidden_voxels_the_arm_fills():
    """carve_state releases hidden voxels touching the arm at a pose; seen voxels always stay."""
    r = robot()
    q = np.zeros(7)
    arm = np.concatenate([m.vertices for m in r.link_meshes_at(q)])
    near = arm[::50][:40]  # points on the arm's surface at q
    far = near + np.array([0.0, 0.0, 2.0])  # the same points 2 m higher: nowhere near the arm
    vs = 0.03
    centres = np.concatenate([near, near, far])
    hidden = np.concatenate([np.zeros(len(near), bool), np.ones(len(near), bool), np.ones(len(far), bool)])
    res = PerceptionResult(occupancy=VoxelOccupancy(centres, vs), points_total=0, points_valid=0, points_self=0,
                           voxels_surface=len(near), voxels_shadow=2 * len(near), seconds=0.0, hidden=hidden)
    out = carve_state(res, r, q)
    assert out.stats["voxels_goal_carved"] == len(near)  # exactly the hidden voxels on the arm
    assert len(out.occupancy) == len(centres) - len(near)
    assert (~out.hidden).sum() == len(near)  # every seen voxel is still there, even on the arm
    assert out.hidden.sum() == len(far)
    with pytest.raises(InvalidRobotState):
        carve_state(res, r, np.full(7, np.nan))


@pytest.mark.parametrize("self_filter", ["image", "radius"])
def test_perception_carves_free_states_as_carve_state_does(self_filter):
    """perceive(..., free_states=(goal,)) (the pipeline's goal carve, its cells worked out on the pool beside the
    shadows) gives the voxels, sub-cells, flags and counts of carve_state on perceive's result, with and without
    a pool, on rendered worlds with a person; a goal that carves nothing leaves the start's result as it is."""
    from concurrent.futures import ThreadPoolExecutor

    from service.perception import perceive
    from trainer.worlds import random_problems, random_world

    r = robot()
    settings = PerceptionSettings(self_filter=self_filter)
    carved = 0
    with ThreadPoolExecutor(1) as pool:
        for seed in (0, 3, 7, 11):
            rng = np.random.default_rng(seed)
            world = random_world(rng, robot=r)
            start, goal = random_problems(world, r, rng, 1)[0]
            s, g = RobotState.default(start), RobotState.default(goal)
            depth = render_depth_only(world, r, s, DEFAULT_CAMERA, rng)
            ref = carve_state(perceive(depth, DEFAULT_CAMERA, r, s, settings), r, g)
            for executor in (None, pool):
                got = perceive(depth, DEFAULT_CAMERA, r, s, settings, pool=executor, free_states=(g,))
                np.testing.assert_array_equal(ref.occupancy.centers, got.occupancy.centers)
                if self_filter == "image":
                    np.testing.assert_array_equal(ref.occupancy.cells, got.occupancy.cells)
                np.testing.assert_array_equal(ref.hidden, got.hidden)
                np.testing.assert_array_equal(ref.assumed, got.assumed)
                assert got.voxels_shadow == ref.voxels_shadow
                assert got.stats.get("voxels_goal_carved", 0) == ref.stats.get("voxels_goal_carved", 0)
                assert got.stats["voxels_carved"] == ref.stats["voxels_carved"]
            carved += ref.stats.get("voxels_goal_carved", 0)
    assert carved > 0  # some goal released something, so the folded carve had work
    with pytest.raises(InvalidRobotState):
        perceive(depth, DEFAULT_CAMERA, r, s, settings, free_states=(np.full(7, np.nan),))


def test_an_arm_the_image_border_cuts_is_continued_out_of_view_over_seen_free_floor():
    """Rule 6c (problem 41 of the hard set): a camera looking down sees a person's arm leave the image sideways;
    the floor under the part out of view is seen free (the frustum widens downwards), so nothing holds that part
    up (rule 6b) and only the border rule keeps it. The bar stands for the arm: 0.8 m long, 8 cm thick, centred on
    the image's edge at 2.1 m depth."""
    from tests.test_trim import occupied

    pose = look_at(np.array([0.9, -0.7, 2.4]), np.array([0.9, -0.7, 0.0]), up=np.array([1.0, 0.0, 0.0]))
    camera = Camera(320, 240, np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]]), pose)
    depth_m = 2.4 - 0.305
    centre = np.array([0.9, -0.7, 0.305]) + pose[:3, 0] * depth_m * 160 / 500  # on the image's right edge
    bar = Box((0.08, 0.8, 0.08), translation(centre))
    frame = render_depth_only(World(seed=0, obstacles=(bar,)), robot(), FOLDED, camera)
    lo, hi = (np.asarray(b) for b in PerceptionSettings().workspace)
    points = np.random.default_rng(3).uniform(-0.5, 0.5, (4000, 3)) * bar.size + centre  # inside the bar
    points = points[np.all((points > lo) & (points < hi), axis=1)]
    pc = (points - pose[:3, 3]) @ pose[:3, :3]
    out_of_view = 500 * pc[:, 0] / pc[:, 2] + 160 > 320
    assert 500 < out_of_view.sum() < len(points) - 500
    # the bar's top is > 1 m above the floor: the person-deep shadow (rule 5) would hold the part out of view
    # up too; at 0.42 m only rule 6c does
    shallow = dict(tall_shadow_depth=0.42)
    without = perceive(frame, camera, robot(), FOLDED, PerceptionSettings(border_reach=0.0, **shallow))
    assert (~occupied(without.occupancy, points[out_of_view])).mean() > 0.5  # the gap the rule closes
    seen = perceive(frame, camera, robot(), FOLDED, PerceptionSettings(**shallow))
    assert seen.stats["voxels_cut_by_border"] > 0
    assert occupied(seen.occupancy, points).all()


def test_within_reach_of_what_is_seen_is_never_less_than_the_reach():
    """frustum.within (rule 6b's reach): every cell within the reach of an occupied cell is marked, and cells
    far beyond it (more than reach + a block's diagonal) are not."""
    from service import frustum

    grid = np.zeros((60, 50, 40), bool)
    grid[10, 10, 10] = True
    near = frustum.within(grid, 0.6, 0.03)
    idx = np.argwhere(np.ones(grid.shape, bool))
    dist = np.linalg.norm((idx - [10, 10, 10]) * 0.03, axis=1)
    flat = near.reshape(-1)
    assert flat[dist <= 0.6].all()
    assert not flat[dist > 0.6 + 2 * 0.12 * np.sqrt(3)].any()
    assert not frustum.within(np.zeros_like(grid), 0.6, 0.03).any()


def test_perception_with_a_pool_gives_the_same_occupancy():
    """What runs on an executor's thread (the pipeline's overlap: the robot's render, the static bodies' shadow,
    the start's carve, a person's deep shadow, the trim of the seen voxels) changes nothing: the same voxels,
    sub-cell masks, hidden and assumed flags and counts, on rendered worlds with a person, with the static
    bodies' image drawn afresh (a new camera) and found cached."""
    from concurrent.futures import ThreadPoolExecutor

    from service.perception import clear_render_cache, perceive
    from trainer.worlds import random_world

    r = robot()
    with ThreadPoolExecutor(1) as pool:
        for seed, fresh in ((0, True), (3, False), (7, True)):
            rng = np.random.default_rng(seed)
            depth = render_depth_only(random_world(rng, robot=r), r, FOLDED, DEFAULT_CAMERA, rng)
            alone = perceive(depth, DEFAULT_CAMERA, r, FOLDED)
            if fresh:  # the pool draws the static bodies and works out their shadow itself
                clear_render_cache()
            beside = perceive(depth, DEFAULT_CAMERA, r, FOLDED, pool=pool)
            assert beside.stats["static_cache_hit"] is not fresh
            assert alone.stats["voxels_trimmed"] > 0  # the trim ran, so the thread had work
            np.testing.assert_array_equal(alone.occupancy.centers, beside.occupancy.centers)
            np.testing.assert_array_equal(alone.occupancy.cells, beside.occupancy.cells)
            np.testing.assert_array_equal(alone.hidden, beside.hidden)
            np.testing.assert_array_equal(alone.assumed, beside.assumed)
            def counts(result):  # the render cache's hit flag and the seconds differ between two calls
                return {k: v for k, v in result.stats.items() if not k.startswith("seconds") and k != "static_cache_hit"}

            assert counts(alone) == counts(beside)
