"""service.trim (perception's rule 8) on rendered, noisy frames: a seen table top keeps every part of the
true table occupied while the space just above it, which the camera saw to be free, is released; occluded
voxels and voxels with pixels that have no reading are never trimmed."""

from __future__ import annotations

import numpy as np
import pytest

from service import trim
from service.camera import look_at, realsense_d435
from service.perception import PerceptionSettings, perceive
from service.scene import FULL_CELL, Box, VoxelOccupancy, translation
from trainer.render import render_depth_only
from trainer.worlds import World

from .engine_helpers import robot

FOLDED = np.array([0.0, -1.2, 0.0, 2.5, 0.0, -1.0, 0.0])  # the arm up and back, clear of the table
TABLE = Box((0.6, 0.5, 0.04), translation((0.85, -0.45, -0.22)))  # top face at z = -0.20
TOP_Z = -0.20
# 1.3 m from the table, looking down at it from 45 degrees
CAMERA = realsense_d435(640, 480, look_at(np.array([1.75, -0.45, 0.7]), np.array([0.85, -0.45, -0.2])))
ON = PerceptionSettings(trim=trim.TrimSettings(enabled=True))
OFF = PerceptionSettings(trim=trim.TrimSettings(enabled=False))


def occupied(occ: VoxelOccupancy, points: np.ndarray) -> np.ndarray:
    """(N,) True where a point lies in an occupied voxel, or for a trimmed voxel in an occupied sub-cell."""
    v = occ.voxel_size
    lo = occ.centers.min(0) - v / 2
    key = lambda idx: (idx[:, 0] * 100_000 + idx[:, 1]) * 100_000 + idx[:, 2]  # noqa: E731
    vox = np.floor((occ.centers - lo) / v).astype(np.int64)
    cells = occ.cells if occ.cells is not None else np.full(len(occ), FULL_CELL, np.uint32)
    table = dict(zip(key(vox).tolist(), cells.tolist()))
    f = (points - lo) / v
    idx = np.floor(f).astype(np.int64)
    sub = np.minimum(np.floor((f - idx) * 3).astype(np.int64), 2)
    bit = (sub[:, 0] * 3 + sub[:, 1]) * 3 + sub[:, 2]
    got = np.array([table.get(k, 0) for k in key(idx).tolist()], np.int64)
    return ((got >> bit) & 1) == 1


@pytest.fixture(scope="module")
def frames():
    world = World(seed=0, obstacles=(TABLE,))
    return [render_depth_only(world, robot(), FOLDED, CAMERA, np.random.default_rng(s), noise=True) for s in range(3)]


def _top_points(offset: float, inset: float = 0.06, n: int = 40) -> np.ndarray:
    """A grid of points ``offset`` above the table top, ``inset`` inside its edges."""
    c, (sx, sy, _) = TABLE.pose[:3, 3], TABLE.size
    xs = np.linspace(c[0] - sx / 2 + inset, c[0] + sx / 2 - inset, n)
    ys = np.linspace(c[1] - sy / 2 + inset, c[1] + sy / 2 - inset, n)
    x, y = np.meshgrid(xs, ys)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, TOP_Z + offset)], axis=1)


def test_trimmed_table_top_keeps_the_table_and_releases_the_space_above_it(frames):
    top = _top_points(-0.002)  # just under the true top face: inside the table
    above = _top_points(0.022)  # 2.2 cm above it: free, and seen to be free
    for depth in frames:
        whole = perceive(depth, CAMERA, robot(), FOLDED, OFF).occupancy
        cut = perceive(depth, CAMERA, robot(), FOLDED, ON).occupancy
        assert cut.cells is not None and (cut.cells != FULL_CELL).sum() > 50
        assert occupied(whole, top).all()
        assert occupied(cut, top).all(), "trimming released part of the true table"
        before, after = occupied(whole, above).mean(), occupied(cut, above).mean()
        print(f"2.2 cm above the top: occupied {before:.2f} whole, {after:.2f} trimmed")
        assert before > 0.3 and after < 0.5 * before


def test_a_sub_cell_hidden_or_without_readings_is_not_observed_free():
    """observed_free: no pixel of the cube may have a reading nearer than its far side (within noise), and at
    most max_holes of them none."""
    cam = realsense_d435(320, 240, look_at(np.array([1.5, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])))
    cube = np.array([[-0.005, -0.005, -0.005]])  # 1 cm, 1.5 m straight ahead
    depth = np.full((240, 320), 1.52, np.float32)  # a wall 1.5 cm behind the cube
    args = (0.01, cam.k, cam.pose, 0.2, 5.5, 0.0022)
    assert trim.observed_free(cube, args[0], depth, *args[1:])[0]
    hidden = depth.copy()
    hidden[120, 160] = 1.2  # one nearer reading in front of the cube
    assert not trim.observed_free(cube, args[0], hidden, *args[1:])[0]
    near = depth.copy()
    near[120, 160] = 1.46  # 3.5 cm in front of the cube: more than the noise allows
    assert not trim.observed_free(cube, args[0], near, *args[1:])[0]
    hole = depth.copy()
    hole[118:123, 157:163] = np.nan  # none of the cube's pixels reads
    assert not trim.observed_free(cube, args[0], hole, *args[1:])[0]
    hole = depth.copy()
    hole[120, 159] = np.nan  # one pixel without a reading
    big = np.array([[-0.015, -0.015, -0.015]])  # 3 cm: about 36 pixels
    one_hole = trim.observed_free(big, 0.03, hole, *args[1:])[0]
    strict = trim.observed_free(big, 0.03, hole, *args[1:], settings=trim.TrimSettings(max_holes=0.0))[0]
    assert one_hole and not strict  # a random dropout among many readings does not hide it
    holes = depth.copy()
    holes[110:131, 150:171] = np.nan  # none of its pixels reads
    assert not trim.observed_free(big, 0.03, holes, *args[1:])[0]
    arm = np.zeros(depth.shape, bool)
    arm[120, 160] = True  # the same nearer reading where the planned arm is: what it hides continues behind
    assert trim.observed_free(cube, args[0], hidden, *args[1:], arm=arm)[0]


def test_noise_the_model_does_not_expect_keeps_voxels_whole(frames):
    """Readings three times noisier than sigma(z) fail the planarity test: (almost) nothing is trimmed (within
    a metre of the camera, where sigma(z) is below a millimetre, the fixed 1 mm of slack still lets a few pass)."""
    rng = np.random.default_rng(7)
    z = frames[0]
    noisy = z + (rng.normal(0, 1, z.shape) * 3 * 0.0022 * z * z).astype(np.float32)
    normal = (perceive(z, CAMERA, robot(), FOLDED, ON).occupancy.cells != FULL_CELL).sum()
    cut = perceive(noisy, CAMERA, robot(), FOLDED, ON).occupancy
    trimmed = 0 if cut.cells is None else (cut.cells != FULL_CELL).sum()
    assert normal > 100 and trimmed <= 0.05 * normal, (normal, trimmed)


# ------------------------------------------------------------------ the surface's noise in front of it

STEEP = realsense_d435(640, 480, look_at(np.array([1.5, -0.45, 2.3]), np.array([0.85, -0.45, -0.2])))  # 2.6 m away
RAISED_BY = 0.036  # metres above the table top: into the voxel above the top's (3.6 cm is within 3 sigma at 2.6 m)


def _raise(depth: np.ndarray, camera, rows: slice, cols: slice, height: float) -> np.ndarray:
    """A copy of ``depth`` whose pixels (rows, cols) read a point ``height`` above where they read now."""
    out = depth.copy()
    k_inv, rot = np.linalg.inv(camera.k), camera.pose[:3, :3]
    for r in range(rows.start, rows.stop):
        for c in range(cols.start, cols.stop):
            up = (rot @ (k_inv @ np.array([c + 0.5, r + 0.5, 1.0])))[2]  # height gained per metre of depth
            out[r, c] = depth[r, c] + height / up
    return out


def _voxel_kept(occ: VoxelOccupancy, settings: PerceptionSettings, point: np.ndarray) -> bool:
    lo = np.asarray(settings.workspace[0])
    key = np.floor((occ.centers - lo) / occ.voxel_size + 1e-9).astype(np.int64)
    return bool((key == np.floor((point - lo) / occ.voxel_size).astype(np.int64)).all(axis=1).any())


@pytest.fixture(scope="module")
def steep_table():
    world = World(seed=0, obstacles=(TABLE,))
    return render_depth_only(world, robot(), FOLDED, STEEP, np.random.default_rng(0), noise=False)


@pytest.mark.parametrize("patch, dropped", [((1, 2), True), ((6, 6), False)])
def test_a_voxel_holding_only_the_tables_noise_is_dropped_and_a_thing_on_the_table_is_kept(steep_table, patch,
                                                                                          dropped):
    """Two readings 3.6 cm above a table 2.6 m away (sigma 1.5 cm) are the table's noise: the voxel above the
    top that holds only them is dropped. A 6 x 6 pixel patch raised as much (a 4 cm box top over four voxels)
    is something standing on the table: every voxel of it stays, and so does everything with the rule off."""
    rows, cols = slice(240, 240 + patch[0]), slice(320, 320 + patch[1])
    depth = _raise(steep_table, STEEP, rows, cols, RAISED_BY)
    k_inv, rot, eye = np.linalg.inv(STEEP.k), STEEP.pose[:3, :3], STEEP.pose[:3, 3]
    raised = np.array([rot @ (k_inv @ np.array([c + 0.5, r + 0.5, 1.0])) * depth[r, c] + eye
                       for r in range(rows.start, rows.stop) for c in range(cols.start, cols.stop)])
    assert np.allclose(raised[:, 2], TOP_Z + RAISED_BY, atol=1e-4)
    on, off = PerceptionSettings(), PerceptionSettings(trim=trim.TrimSettings(stray_p=0.0))
    seen_on = perceive(depth, STEEP, robot(), FOLDED, on)
    seen_off = perceive(depth, STEEP, robot(), FOLDED, off)
    assert all(_voxel_kept(seen_off.occupancy, off, p) for p in raised)
    assert seen_off.stats["voxels_surface_noise"] == 0
    kept = [_voxel_kept(seen_on.occupancy, on, p) for p in raised]
    if dropped:
        assert not any(kept) and seen_on.stats["voxels_surface_noise"] >= 1
    else:
        assert all(kept), "a voxel of the thing on the table was dropped as noise"
    assert occupied(seen_on.occupancy, _top_points(-0.002)).all(), "the table itself lost a voxel"


def test_noise_in_front_of_an_upright_surface_is_kept(steep_table):
    """The same two readings in front of a surface tilted more than 30 degrees from horizontal (a person's side
    is curved where a table is flat): kept."""
    board = Box((0.04, 0.5, 0.6), translation((0.6, -0.45, 0.0)))  # upright, facing the camera at +x
    cam = realsense_d435(640, 480, look_at(np.array([3.2, -0.45, 0.2]), np.array([0.6, -0.45, 0.0])))
    depth = render_depth_only(World(seed=0, obstacles=(board,)), robot(), FOLDED, cam, np.random.default_rng(0),
                              noise=False)
    near = depth.copy()
    near[240, 320:322] -= 0.04  # 4 cm nearer: into the voxel in front of the board's
    k_inv, rot, eye = np.linalg.inv(cam.k), cam.pose[:3, :3], cam.pose[:3, 3]
    point = rot @ (k_inv @ np.array([320.5, 240.5, 1.0])) * near[240, 320] + eye
    assert _voxel_kept(perceive(near, cam, robot(), FOLDED, PerceptionSettings()).occupancy, PerceptionSettings(),
                       point)


def test_the_arms_dropouts_count_as_its_pixels():
    """Perception's arm mask for the trim: the arm's readings and its dropouts (no reading inside its dilated
    silhouette) where it is in front of the static bodies; a hole outside the silhouette or behind a static
    body, or a reading that is not the arm's, is not the arm."""
    from service.perception import _arm_pixels

    inf, nan = np.inf, np.nan
    is_robot = np.array([True, False, False, False, False, False])
    z = np.array([2.0, nan, nan, 2.0, nan, 2.0])
    zsurf = np.array([2.0, 2.0, inf, 2.0, 2.5, inf])
    zstatic = np.array([inf, inf, inf, inf, 2.2, inf])
    assert _arm_pixels(is_robot, z, zsurf, zstatic).tolist() == [True, True, False, False, False, False]
