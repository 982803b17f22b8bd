"""service.perception with rendered RealSense-like frames: occupancy where obstacles are, the hidden back,
the noise-aware self-filter, REP 118 depth encodings, the floor, and typed errors for bad frames."""

from __future__ import annotations

import numpy as np
import pytest

from service.camera import DEFAULT_CAMERA, realsense_d435
from service.collision import CollisionChecker
from service.perception import BadFrame, PerceptionSettings, depth_to_metres, perceive
from service.robot import FLOOR_Z, InvalidRobotState
from service.scene import Box, Scene, translation
from trainer.render import render_depth_only
from trainer.worlds import World

from .engine_helpers import empty_checker, free_states, link_points, robot

SMALL = realsense_d435(320, 240, DEFAULT_CAMERA.pose)  # same pose, quarter the pixels
FOLDED = np.array([0.0, -1.2, 0.0, 2.5, 0.0, -1.0, 0.0])  # the arm up and back, clear of the workspace
# A 0.3 m cube between the training camera and the robot, within the arm's reach.
CUBE_CENTRE = np.array([0.95, -0.6, 0.0])
CUBE = Box((0.3, 0.3, 0.3), translation(CUBE_CENTRE))
VOXEL_DIAG = 0.03 * np.sqrt(3.0)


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


@pytest.fixture(scope="module")
def cube_frame():
    world = World(seed=0, obstacles=(CUBE,))
    return render_depth_only(world, robot(), FOLDED, DEFAULT_CAMERA)


@pytest.fixture(scope="module")
def cube_seen(cube_frame):
    return perceive(cube_frame, DEFAULT_CAMERA, robot(), FOLDED)


# ----------------------------------------------------------------------------- occupancy of a box


def test_box_occupancy_is_where_the_box_is_and_nowhere_else(cube_seen):
    occ = cube_seen.occupancy
    assert cube_seen.voxels_surface > 50 and cube_seen.voxels_shadow > 0
    d = CUBE.signed_distance(occ.centers)
    # every voxel is at the box, or in its shadow (at most shadow_depth behind it)
    settings = PerceptionSettings()
    assert d.max() <= settings.tall_shadow_depth + VOXEL_DIAG, d.max()
    # nothing nearer the camera than the cube's own extent towards it (its support in that direction)
    u = DEFAULT_CAMERA.pose[:3, 3] - CUBE_CENTRE
    u /= np.linalg.norm(u)
    assert np.all((occ.centers - CUBE_CENTRE) @ u <= 0.15 * np.abs(u).sum() + VOXEL_DIAG / 2)
    # the visible faces are covered
    front = CUBE_CENTRE + np.stack([np.full(200, 0.15 - 0.005), *np.random.default_rng(0).uniform(-0.14, 0.14, (2, 200))], 1)
    assert _voxel_cover(occ, front).mean() > 0.97


def test_box_occupancy_collides_where_the_box_is_and_not_elsewhere(cube_seen):
    r = robot()
    rng = np.random.default_rng(5)
    perceived = CollisionChecker(r, cube_seen.scene())
    touching = _states_touching(Scene((CUBE,)), 60, rng, near=(CUBE_CENTRE, 0.5))
    assert len(touching) >= 40
    assert not perceived.check(touching).any()  # each state touching the box collides with its occupancy
    # states clear of the box by more than the shadow are free against the occupancy
    inflate = 2 * (PerceptionSettings().tall_shadow_depth + VOXEL_DIAG)
    grown = Scene((Box(tuple(np.add(CUBE.size, inflate)), CUBE.pose),), floor_z=FLOOR_Z)
    far = free_states(rng, 400, CollisionChecker(r, grown))
    assert perceived.check(far).all()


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
    surface_only = perceive(cube_frame, DEFAULT_CAMERA, r, FOLDED, PerceptionSettings(shadow_depth=1e-6,
                                                                                      tall_shadow_depth=1e-6))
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


@pytest.fixture(scope="module")
def empty_world():
    return World(seed=0)


def test_self_filter_removes_the_robots_own_noisy_points(empty_world):
    r = robot()
    rng = np.random.default_rng(17)
    states = free_states(rng, 10)
    ok, ghosts, ghosts_fixed_margin = [], 0, 0
    for k, q in enumerate(states):
        depth = render_depth_only(empty_world, r, q, DEFAULT_CAMERA, np.random.default_rng(100 + k), noise=True)
        seen = perceive(depth, DEFAULT_CAMERA, r, q)
        assert seen.points_self > 1000
        ok.append(CollisionChecker(r, seen.scene()).is_valid(q))
        ghosts += len(seen.occupancy)
        # a fixed 3 cm margin (not noise-aware) leaves ghost voxels of the robot at this range
        ghosts_fixed_margin += len(perceive(depth, DEFAULT_CAMERA, r, q, PerceptionSettings(self_filter_sigmas=0.0)).occupancy)
    print(f"\nstart valid against the perceived empty world: {sum(ok)}/10; ghost voxels {ghosts} "
          f"(fixed 3 cm margin: {ghosts_fixed_margin})")
    assert sum(ok) >= 9, ok
    assert ghosts <= 5
    assert ghosts_fixed_margin > 50


def test_self_filter_keeps_an_obstacle_near_the_arm(empty_world):
    r = robot()
    q = np.array([0.0, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])  # arm extended towards the camera
    wrist = link_points(q, 6).mean(0)
    box = Box((0.15, 0.15, 0.15), translation(wrist + [0.0, 0.0, -0.28]))  # ~12 cm below the hand
    world = World(seed=0, obstacles=(box,))
    assert CollisionChecker(r, Scene((box,))).is_valid(q)
    depth = render_depth_only(world, r, q, DEFAULT_CAMERA, np.random.default_rng(3), noise=True)
    seen = perceive(depth, DEFAULT_CAMERA, r, q)
    occ = seen.occupancy
    at_box = np.abs(box.signed_distance(occ.centers)) < 0.03
    assert at_box.sum() >= 15, at_box.sum()
    perceived = CollisionChecker(r, seen.scene())
    assert perceived.is_valid(q)
    touching = _states_touching(Scene((box,)), 30, np.random.default_rng(4), near=(box.pose[:3, 3], 0.4))
    assert len(touching) >= 15
    assert (~perceived.check(touching)).mean() >= 0.9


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
    low = seen.occupancy.centers[:, 2] < FLOOR_Z + 0.15
    assert low.sum() == 0, seen.occupancy.centers[low][:5]
    # without the known floor, the same readings would become voxels
    raw = perceive(depth, SMALL, r, FOLDED, PerceptionSettings(floor_z=None))
    assert (raw.occupancy.centers[:, 2] < FLOOR_Z + 0.15).sum() > 50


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
    with pytest.raises(BadFrame):
        perceive(np.ones(shape, np.float32), SMALL, robot(), FOLDED)


def test_bad_start_state_raises_typed_error():
    depth = np.full((H, W), 2.0, np.float32)
    with pytest.raises(InvalidRobotState):
        perceive(depth, SMALL, robot(), np.zeros(6))
    with pytest.raises(InvalidRobotState):
        perceive(depth, SMALL, robot(), np.full(7, np.nan))


@pytest.mark.parametrize(
    "kwargs",
    [dict(voxel_size=0.0), dict(voxel_size=1.0), dict(min_range=2.0, max_range=1.0), dict(pixel_stride=0)],
)
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        PerceptionSettings(**kwargs)


def test_carve_state_frees_only_hidden_voxels_the_arm_fills():
    """carve_state releases hidden voxels touching the arm at a pose; seen voxels always stay."""
    import numpy as _np

    from service.perception import PerceptionResult, carve_state
    from service.robot import load_robot
    from service.scene import VoxelOccupancy

    robot = load_robot()
    q = _np.zeros(7)
    arm = _np.concatenate([m.vertices for m in robot.link_meshes_at(q)])
    near = arm[::50][:40]  # points on the arm's surface at q
    far = near + _np.array([0.0, 0.0, 2.0])  # the same points 2 m higher: nowhere near the arm
    vs = 0.03
    centres = _np.concatenate([near, near, far])
    hidden = _np.concatenate([_np.zeros(len(near), bool), _np.ones(len(near), bool), _np.ones(len(far), bool)])
    res = PerceptionResult(occupancy=VoxelOccupancy(centres, vs), points_total=0, points_valid=0, points_self=0,
                           voxels_surface=len(near), voxels_shadow=2 * len(near), seconds=0.0, hidden=hidden)
    out = carve_state(res, robot, q)
    assert out.stats["voxels_goal_carved"] == len(near)  # exactly the hidden voxels on the arm
    assert len(out.occupancy) == len(centres) - len(near)
    assert (~out.hidden).sum() == len(near)  # every seen voxel is still there, even on the arm
    assert out.hidden.sum() == len(far)
    with pytest.raises(Exception):
        carve_state(res, robot, _np.full(7, _np.nan))
