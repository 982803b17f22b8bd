"""Perception's compiled kernels give exactly what the plain numpy / SciPy formulation of the same rule
gives: the readings' back-projection and crop, the exact squared distance transform, the lattice of a
grid, the trim's neighbour sums and corner tests, the body-volume lookup's pruning, the carve that skips
bodies no hidden voxel is near, and the static bodies' shadow kept with their cached image.

The references here are the formulations the kernels replaced (so a kernel that drops a reading, a
neighbour or a corner fails), not the kernels themselves."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit
from scipy import ndimage
from scipy.spatial.transform import Rotation

from service import carve, edt, frustum, selfmask, trim
from service._prepass import _tri_cube
from service.camera import DEFAULT_CAMERA, realsense_d435
from service.perception import (PerceptionSettings, _arm_pixels, _carve_volume, _clusters, depth_to_metres,
                                _inside_volume, _person_march, _person_rays, _pixel_rays, _readings,
                                _robot_bodies, _surface, _volume_pack, clear_render_cache, perceive)
from trainer.render import render_depth_only
from trainer.worlds import World

from .engine_helpers import robot

SMALL = realsense_d435(320, 240, DEFAULT_CAMERA.pose)
REACHING = np.array([0.0, -0.5, 0.0, 0.5, 0.0, 0.5, 0.0])


@pytest.mark.parametrize("shape,density", [((40, 30, 20), 0.01), ((5, 1, 7), 0.2), ((60, 50, 40), 0.0005),
                                           ((3, 3, 3), 1.0), ((1, 1, 9), 0.3), ((25, 25, 25), 0.0)])
def test_squared_distance_is_scipys_exact_distance_squared(shape, density):
    rng = np.random.default_rng(sum(shape))
    seen = rng.random(shape) < density
    got = edt.squared_distance(seen)
    if not seen.any():
        assert np.all(got >= 1e18)
        return
    ref = ndimage.distance_transform_edt(~seen) ** 2
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    assert np.array_equal(got, np.rint(got))  # exact integers
    np.testing.assert_array_equal(edt.within(seen, 0.1, 0.03), ndimage.distance_transform_edt(~seen, sampling=0.03) <= 0.1)


@pytest.mark.parametrize("floor_z", [np.nan, -0.92])
def test_readings_are_the_numpy_back_projection_and_crop(floor_z):
    rng = np.random.default_rng(3)
    cam = SMALL
    z = rng.uniform(0.1, 6.0, cam.height * cam.width)
    z[rng.random(len(z)) < 0.2] = np.nan
    rays = _pixel_rays(cam.width, cam.height, cam.k.tobytes(), cam.pose.tobytes(), 1)
    eye = cam.pose[:3, 3]
    lo, hi = np.array([-1.41, -1.7, -0.95]), np.array([1.9, 1.3, 1.5])
    pix, zz, pts, n_valid = _readings(z, rays, eye, lo, hi, 0.2, 5.5, floor_z, 0.04, 2.5, 0.0022)
    ref_pix = np.flatnonzero(np.isfinite(z))
    ref_z = z[ref_pix]
    ref_pts = rays[ref_pix] * ref_z[:, None] + eye
    in_range = (ref_z >= 0.2) & (ref_z <= 5.5)
    ref_keep = in_range & np.all((ref_pts >= lo) & (ref_pts < hi), axis=1)
    if np.isfinite(floor_z):
        ref_keep &= ref_pts[:, 2] > floor_z + (0.04 + 2.5 * 0.0022 * np.square(ref_z))
    np.testing.assert_array_equal(pix, ref_pix[ref_keep])  # only the kept readings, in pixel order
    np.testing.assert_array_equal(zz, ref_z[ref_keep])
    np.testing.assert_array_equal(pts, ref_pts[ref_keep])
    assert n_valid == int(in_range.sum())
    assert 0 < ref_keep.sum() < len(ref_keep)  # the crop and range both bite


@pytest.mark.parametrize("min_points", [1, 2, 5])
def test_surface_is_the_bincount_threshold(min_points):
    """The cells holding at least min_points readings: np.bincount's counts over the grid, thresholded."""
    rng = np.random.default_rng(min_points)
    dims = np.array([9, 7, 5])
    key = rng.integers(0, int(np.prod(dims)), 600) // 3 * 3  # repeats: counts from 0 to over min_points
    ref = np.bincount(key, minlength=int(np.prod(dims))).reshape(tuple(dims)) >= min_points
    got = _surface(key, min_points, dims)
    np.testing.assert_array_equal(got, ref)
    assert 0 < ref.sum() < ref.size
    assert not _surface(np.zeros(0, np.int64), min_points, dims).any()


def test_arm_pixels_is_the_numpy_expression():
    rng = np.random.default_rng(8)
    n = 5000
    is_robot = rng.random(n) < 0.2
    z = rng.uniform(0.5, 3.0, n).astype(np.float32)
    z[rng.random(n) < 0.3] = np.nan
    zsurf = np.where(rng.random(n) < 0.5, rng.uniform(0.5, 3.0, n), np.inf).astype(np.float32)
    zstatic = np.where(rng.random(n) < 0.5, rng.uniform(0.5, 3.0, n), np.inf).astype(np.float32)
    ref = (is_robot | (np.isnan(z) & np.isfinite(zsurf))) & (zsurf < zstatic)
    np.testing.assert_array_equal(_arm_pixels(is_robot, z, zsurf, zstatic), ref)
    assert 0 < ref.sum() < n


def test_hidden_below_within_a_box_is_the_whole_grid_scan():
    """hidden_below told the box of the occupied cells fills the same cells as the scan of every column."""
    rng = np.random.default_rng(9)
    cam = SMALL
    lo, vs = np.array([-1.41, -1.7, -0.95]), 0.03
    occupied = np.zeros((110, 100, 82), bool)
    occupied[60:70, 30:45, 40:50] = rng.random((10, 15, 10)) < 0.3  # things in front of the camera
    depth = rng.uniform(1.5, 4.0, (cam.height, cam.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    ref = frustum.hidden_below(occupied, depth, cam, 1, lo, vs)
    idx = np.argwhere(occupied)
    got = frustum.hidden_below(occupied, depth, cam, 1, lo, vs, (idx.min(0), idx.max(0) + 1))
    np.testing.assert_array_equal(got, ref)
    assert ref.any()


def test_person_shadow_cut_in_its_box_is_the_whole_grid_distance_cut():
    """A person's deep shadow (her voxels' rays | her pixels' rays) cut to her reach over _person_rays' box is
    the cut by SciPy's distance transform over the whole grid: no marked cell lies outside the box."""
    rng = np.random.default_rng(10)
    st = PerceptionSettings()
    lo, vs = np.asarray(st.workspace[0]), st.voxel_size
    dims = np.ceil((np.asarray(st.workspace[1]) - lo) / vs).astype(np.int64)
    eye = np.array([1.35, -0.28, 0.3])  # half a metre away: pixel rays part from their voxels' rays by cells
    surface = np.zeros(tuple(dims), bool)
    i, j = np.floor((np.array([0.9, -0.4]) - lo[:2]) / vs).astype(int)
    surface[i:i + 3, j:j + 8, 5:62] = rng.random((3, 8, 57)) < 0.6  # a person-sized cluster, 1.7 m tall
    surface[i + 20, j, 30] = True  # and something small
    clusters = _clusters(surface, frustum.lattice(surface), lo, vs, st)
    assert clusters.is_tall.any() and not clusters.is_tall.all()
    cells = np.argwhere(surface)
    readings = lo + (cells + rng.uniform(0.05, 0.95, cells.shape)) * vs  # one reading in each seen voxel
    key = np.ravel_multi_index(cells.T, tuple(dims))
    rays, box, near = _person_rays(clusters, tuple(dims), lo, vs, eye, st, readings, key)
    deep = _person_march(clusters, tuple(dims), lo, vs, eye, st) | rays
    beyond = deep.copy()
    beyond[box] = False
    assert not beyond.any()  # the box holds every cell her shadow marks
    got = np.zeros_like(deep)
    got[box] = deep[box] & near
    person = np.zeros_like(surface)
    person[tuple(clusters.idx[clusters.tall_voxels].T)] = True
    reach = st.tall_shadow_reach + vs * np.sqrt(3.0) / 2.0
    ref = deep & (ndimage.distance_transform_edt(~person) * vs <= reach)
    np.testing.assert_array_equal(got, ref)
    assert ref.sum() > 1000 and (deep & ~ref).any()  # a deep shadow, and the reach cuts it


@pytest.mark.parametrize("shape", [(111, 100, 82), (9, 6, 13), (4, 4, 4), (1, 7, 2)])
def test_within_blocks_is_the_padded_block_formulation(shape):
    """frustum.within: blocks of 4 cells holding an occupied cell, their distance transform, each block's
    verdict spread to its cells: numpy's reshape-and-repeat of the same rule (grids that are no multiple of 4)."""
    rng = np.random.default_rng(sum(shape))
    grid = rng.random(shape) < (0.0005 if shape[0] > 100 else 0.05)
    grid.reshape(-1)[0] = True
    b, vs, reach = 4, 0.03, 0.2
    nb = -(-np.asarray(shape) // b)
    padded = np.zeros(tuple(nb * b), bool)
    padded[: shape[0], : shape[1], : shape[2]] = grid
    coarse = padded.reshape(nb[0], b, nb[1], b, nb[2], b).any(axis=(1, 3, 5))
    near = ndimage.distance_transform_edt(~coarse) * (b * vs) <= reach + b * vs * np.sqrt(3.0)
    ref = near.repeat(b, 0).repeat(b, 1).repeat(b, 2)[: shape[0], : shape[1], : shape[2]]
    got = frustum.within(grid, reach, vs)
    np.testing.assert_array_equal(got, ref)
    assert not frustum.within(np.zeros(shape, bool), reach, vs).any()


@pytest.mark.parametrize("stride,scale,radius", [(1, 1, 2), (2, 1, 1), (1, 2, 2), (2, 2, 0)])
def test_classify_is_the_window_rule_pixel_by_pixel(stride, scale, radius):
    """selfmask.classify against the rule written out per strided pixel: the window of rendered blocks within
    ``radius`` of its block; robot = a reading within the band of the window's nearest and farthest robot
    surface; own = its block holds robot; zsurf = that block's depth, else the window's nearest. A silhouette
    in one corner: the columns away from it must stay empty."""
    rng = np.random.default_rng(stride * 10 + scale + radius)
    hb, wb = 24 // scale, 32 // scale
    near = np.full((hb, wb), np.inf, np.float32)
    far = np.full((hb, wb), np.inf, np.float32)
    blob = rng.random((hb // 3, wb // 4)) < 0.7
    near[1:1 + hb // 3, 2:2 + wb // 4] = np.where(blob, rng.uniform(1.0, 1.2, blob.shape), np.inf)
    far[np.isfinite(near)] = near[np.isfinite(near)] + 0.1
    rows, cols = -(-24 // stride), -(-32 // stride)
    z = rng.uniform(0.9, 1.4, (rows, cols)).astype(np.float32)
    z[rng.random(z.shape) < 0.1] = np.nan
    base, sigmas, coeff = 0.01, 2.5, 0.0022
    got = selfmask.classify(near, far, scale, radius * scale, z, stride, base, sigmas, coeff)
    ref_robot, ref_own = np.zeros(rows * cols, bool), np.zeros(rows * cols, bool)
    ref_zsurf = np.full(rows * cols, np.inf, np.float32)
    blocks = selfmask.dilation_blocks(radius * scale, scale)
    for i in range(rows):
        for j in range(cols):
            bv, bu = i * stride // scale, j * stride // scale
            win = (slice(max(bv - blocks, 0), bv + blocks + 1), slice(max(bu - blocks, 0), bu + blocks + 1))
            robot_here = np.isfinite(near[win])
            if not robot_here.any():
                continue
            zmin, zmax = near[win][robot_here].min(), far[win][robot_here].max()
            n = i * cols + j
            ref_own[n] = np.isfinite(near[bv, bu])
            ref_zsurf[n] = near[bv, bu] if ref_own[n] else zmin
            if np.isfinite(z[i, j]):
                m = base + sigmas * coeff * float(z[i, j]) ** 2
                ref_robot[n] = zmin - m <= z[i, j] <= zmax + m
    np.testing.assert_array_equal(got[0], ref_robot)
    np.testing.assert_array_equal(got[1], ref_own)
    np.testing.assert_array_equal(got[2], ref_zsurf)
    assert ref_robot.any() and not ref_robot.all() and ref_own.any()


def test_lattice_is_argwhere():
    rng = np.random.default_rng(4)
    for shape in [(7, 5, 3), (1, 1, 1), (20, 1, 4)]:
        g = rng.random(shape) < 0.3
        np.testing.assert_array_equal(frustum.lattice(g), np.argwhere(g))
    assert frustum.lattice(np.zeros((4, 4, 4), bool)).shape == (0, 3)


def test_neighbours_and_their_sums_are_the_sorted_search_over_the_27_neighbourhood():
    rng = np.random.default_rng(5)
    lattice = np.unique(rng.integers(0, 12, (600, 3)), axis=0) + np.array([40, 3, 70])
    s = len(lattice)
    # the formulation the kernels replaced: flat keys in a padded box, sorted, searched
    dims = lattice.max(0) + 3
    flat = ((lattice[:, 0] + 1) * dims[1] + lattice[:, 1] + 1) * dims[2] + lattice[:, 2] + 1
    order = np.argsort(flat)
    keys = flat[order]
    abc = trim._ABC
    off = ((abc[:, 0] - 1) * dims[1] + abc[:, 1] - 1) * dims[2] + abc[:, 2] - 1
    want = flat[:, None] + off[None]
    pos = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
    found = keys[pos] == want
    nb = trim._neighbours(lattice, abc)
    np.testing.assert_array_equal(nb >= 0, found)
    np.testing.assert_array_equal(nb[found], order[pos][found])
    assert found[:, 13].all() and (nb[:, 13] == np.arange(s)).all()  # the centre is the voxel itself
    per = rng.normal(size=(s, 10))
    ref = np.where(found[..., None], per[order[pos]], 0.0).sum(axis=1)
    np.testing.assert_allclose(trim._neighbour_sums(per, nb), ref, rtol=1e-12, atol=1e-12)


def test_plane_fits_are_the_numpy_least_squares():
    """trim._plane_fits (one pass) against the array formulation it replaced: which voxels are fitted and
    their plane, centre and release margin."""
    rng = np.random.default_rng(11)
    ts = trim.TrimSettings()
    rows = []
    for v in range(300):  # neighbourhoods of readings: planes at 1-4 m with noise, some lines, some few points
        n = int(rng.integers(3, 80))
        x, y = rng.normal(scale=0.01, size=n), rng.normal(scale=0.01 if v % 7 else 1e-5, size=n)
        z0 = rng.uniform(1.0, 4.0)
        noise = rng.normal(scale=0.0022 * z0 ** 2 * (1 + v % 3), size=n)
        z = z0 + rng.normal(scale=0.3) * x + rng.normal(scale=0.3) * y + noise
        rows.append([n, x.sum(), y.sum(), z.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum(), (x * z).sum(),
                     (y * z).sum(), (z * z).sum()])
    agg = np.array(rows)
    fx = 615.0
    spread = (ts.min_spread_px / fx) ** 2
    idx, mx, my, mz, b, c, pad = trim._plane_fits(agg, 0.0, 0.0, 0.0, spread, float(ts.min_points), ts.rms_factor,
                                                  ts.rms_slack, 0.0022, ts.base, ts.sigmas, ts.extrapolation)
    n, sx, sy, sz, sxx, sxy, syy, sxz, syz, szz = agg.T
    safe = np.maximum(n, 1.0)
    rmx, rmy, rmz = sx / safe, sy / safe, sz / safe
    cxx, cxy, cyy = sxx - sx * rmx, sxy - sx * rmy, syy - sy * rmy
    cxz, cyz, czz = sxz - sx * rmz, syz - sy * rmz, szz - sz * rmz
    det = cxx * cyy - cxy * cxy
    ok = (n >= ts.min_points) & (det > (spread * safe) ** 2)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    rb, rc = (cyy * cxz - cxy * cyz) * inv, (cxx * cyz - cxy * cxz) * inv
    rms = np.sqrt(np.maximum(czz - rb * cxz - rc * cyz, 0.0) / safe)
    sigma = 0.0022 * rmz * rmz
    ok &= rms <= ts.rms_factor * sigma + ts.rms_slack
    ref = np.nonzero(ok)[0]
    np.testing.assert_array_equal(idx, ref)
    assert 0 < len(ref) < len(agg)  # both the fits and the refusals (lines, few points, rough) occur
    unexplained = np.sqrt(np.maximum(rms[ref] ** 2 - sigma[ref] ** 2, 0.0))
    ref_pad = ts.base + ts.sigmas * rms[ref] / np.sqrt(n[ref]) * ts.extrapolation + ts.sigmas * unexplained
    for got, want in ((mx, rmx[ref]), (my, rmy[ref]), (mz, rmz[ref]), (b, rb[ref]), (c, rc[ref]), (pad, ref_pad)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_in_front_is_the_corner_plane_test():
    rng = np.random.default_rng(6)
    n = 400
    pose = DEFAULT_CAMERA.pose
    rot, eye = pose[:3, :3], pose[:3, 3]
    centres = eye + rng.normal(size=(n, 3)) * 1.5
    s = 0.01
    mx, my = rng.normal(scale=0.2, size=n), rng.normal(scale=0.2, size=n)
    mz = ((centres - eye) @ rot)[:, 2] + rng.normal(scale=0.03, size=n)
    b, c, pad = rng.normal(scale=0.3, size=n), rng.normal(scale=0.3, size=n), rng.uniform(0, 0.02, n)
    free, gap = trim._in_front(centres, s, eye.copy(), rot.copy(), mx, my, mz, b, c, pad, trim._SUB_CORNERS)
    corners = centres[:, None, :] - 1.5 * s + trim._CORNERS[None] * s
    cam = (corners - eye) @ rot
    cz = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        plane = mz[:, None] + b[:, None] * (cam[..., 0] / cz - mx[:, None]) + c[:, None] * (cam[..., 1] / cz - my[:, None])
    front = (cz > 0) & (cz < plane - pad[:, None])
    ref = front[:, trim._SUB_CORNERS].all(axis=2)
    np.testing.assert_array_equal(free, ref)
    assert 0 < ref.sum() < ref.size
    whole = ref.all(axis=1)
    np.testing.assert_allclose(gap[whole], (plane - cz)[whole].min(axis=1), rtol=0, atol=1e-12)


def test_seen_readings_and_their_moments_are_the_numpy_formulation():
    """trim.seen_readings (the readings in seen voxels, in normalised image coordinates) and trim._moments
    (the per-voxel sums) against the searchsorted / matmul / bincount formulation they replace."""
    rng = np.random.default_rng(12)
    pose = DEFAULT_CAMERA.pose
    dims = np.array([40, 50, 30])
    seen_flat = np.sort(rng.choice(int(np.prod(dims)), 300, replace=False))
    key = np.concatenate([rng.choice(seen_flat, 4000), rng.integers(0, int(np.prod(dims)), 1000)])
    rng.shuffle(key)
    pts = pose[:3, 3] + (pose[:3, :3] @ np.stack([rng.normal(0, 0.4, len(key)), rng.normal(0, 0.3, len(key)),
                                                   rng.uniform(0.5, 4.0, len(key))])).T
    x, y, z, voxel_of = trim.seen_readings(pts, key, seen_flat, pose)
    pos = np.minimum(np.searchsorted(seen_flat, key), len(seen_flat) - 1)
    hit = seen_flat[pos] == key
    cam = (pts[hit] - pose[:3, 3]) @ pose[:3, :3]
    assert 0 < hit.sum() < len(key)
    np.testing.assert_array_equal(voxel_of, pos[hit])
    np.testing.assert_allclose(z, cam[:, 2], rtol=1e-14, atol=0)
    np.testing.assert_allclose(x, cam[:, 0] / cam[:, 2], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(y, cam[:, 1] / cam[:, 2], rtol=1e-13, atol=1e-15)
    o = x.mean(), y.mean(), z.mean()
    a, b, c = x - o[0], y - o[1], z - o[2]
    ref = np.stack([np.bincount(voxel_of, w, minlength=len(seen_flat))
                    for w in (np.ones_like(a), a, b, c, a * a, a * b, b * b, a * c, b * c, c * c)], axis=1)
    np.testing.assert_array_equal(trim._moments(x, y, z, *o, voxel_of, len(seen_flat)), ref)


def test_arm_back_and_label_extent_are_the_numpy_formulation():
    """perception._arm_back (the arm's back behind its silhouette) against numpy's float32 expression, and
    _label_extent against ndimage.minimum / maximum per label."""
    from service.perception import _arm_back, _label_extent

    rng = np.random.default_rng(13)
    n = 5000
    own = rng.random(n) < 0.5
    zsurf = np.where(rng.random(n) < 0.8, rng.uniform(0.5, 3, n), np.inf).astype(np.float32)
    zs = np.where(rng.random(n) < 0.5, rng.uniform(0.5, 3, n), np.inf).astype(np.float32)
    zfar = np.where(np.isfinite(zsurf), zsurf + rng.uniform(0, 0.3, n), np.inf).astype(np.float32)
    arm = own & (zsurf < zs)
    ref = np.where(arm, np.maximum(np.minimum(np.minimum(zfar, zs), zsurf + 0.12), zsurf), np.inf).astype(np.float64)
    out = np.empty(n)
    assert _arm_back(own, zsurf, zs, zfar, np.float32(0.12), out) == bool(arm.any())
    np.testing.assert_array_equal(out, ref)
    assert not _arm_back(np.zeros(n, bool), zsurf, zs, zfar, np.float32(0.12), out) and np.isinf(out).all()
    lab = rng.integers(1, 40, 3000).astype(np.int32)
    z = rng.integers(0, 90, 3000)
    lowest, highest = _label_extent(z, lab, 39)
    idx = np.arange(1, 40)
    np.testing.assert_array_equal(lowest, ndimage.minimum(z, lab, index=idx))
    np.testing.assert_array_equal(highest, ndimage.maximum(z, lab, index=idx))


def _volume_reference(bodies, pts, margin):
    """Every point moved into every body's frame, looked up in its grid: no pruning."""
    from service.perception import VOLUME_CELL

    flat, meta, origins = _volume_pack(bodies[0].robot, tuple(b.key for b in bodies), float(margin))
    out = np.zeros(len(pts), bool)
    for b, body in enumerate(bodies):
        local = (pts - body.pose[:3, 3]) @ body.pose[:3, :3]
        ijk = np.floor((local - origins[b]) / VOLUME_CELL).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < meta[b, 1:]), axis=1)
        i = ijk[ok]
        out[np.flatnonzero(ok)[flat[meta[b, 0] + (i[:, 0] * meta[b, 2] + i[:, 1]) * meta[b, 3] + i[:, 2]] > 0]] = True
    return out


def test_volume_lookup_with_box_pruning_is_the_plain_lookup():
    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    rng = np.random.default_rng(7)
    pts = np.concatenate([rng.uniform([-1.5, -1.7, -1.0], [1.9, 1.3, 1.5], (20000, 3)),
                          np.concatenate([b.pose[:3, 3] for b in bodies]).reshape(-1, 3)
                          + rng.normal(scale=0.08, size=(len(bodies), 3))])
    got = _inside_volume(bodies, pts, 0.026)
    ref = _volume_reference(bodies, pts, 0.026)
    np.testing.assert_array_equal(got, ref)
    assert 0 < ref.sum() < len(ref)


@pytest.mark.parametrize("density", [0.3, 1.0])
def test_volume_carve_on_the_grid_is_the_lookup_of_every_cells_centre(density):
    """_carve_volume clears exactly the cells whose centres the plain volume lookup puts near a body, whatever
    part of the grid the bodies' box covers (the grid's edge included: the lattice is cut short of the arm), and
    with the static bodies' cells kept in their image's memo."""
    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    vs = 0.03
    for lo, hi in (((-1.41, -1.7, -0.95), (1.9, 1.3, 1.5)), ((0.2, -1.0, -0.2), (0.9, 0.1, 0.5))):
        lo = np.asarray(lo)
        dims = np.ceil((np.asarray(hi) - lo) / vs).astype(np.int64)
        mask = np.random.default_rng(9).random(tuple(dims)) < density
        centres = lo + (np.argwhere(mask) + 0.5) * vs
        near = _volume_reference(bodies, centres, 0.026)
        ref = mask.copy()
        ref[tuple(np.argwhere(mask)[near].T)] = False
        memo: dict = {}  # the static bodies' cells kept with their cached image: built, then reused
        for static_memo in (None, memo, memo):
            got = mask.copy()
            assert _carve_volume(bodies, got, lo, vs, 0.026, static_memo) == int(near.sum()) > 0
            np.testing.assert_array_equal(got, ref)
        assert len(memo) == 1


def test_depth_to_metres_is_the_numpy_conversion():
    """One compiled pass gives numpy's float32 metres: mm / 1000 in float32, NaN for 0, NaN, inf and negatives, for
    uint16, float32, float64 and non-contiguous images."""
    def reference(d):
        m = d.astype(np.float32) / 1000.0 if d.dtype == np.uint16 else d.astype(np.float32)
        return np.where(np.isfinite(m) & (m > 0), m, np.nan)

    rng = np.random.default_rng(5)
    mm = rng.integers(0, 65536, (48, 64)).astype(np.uint16)
    mm[0, :5] = [0, 1, 65535, 999, 1000]
    f32 = rng.normal(1.0, 2.0, (48, 64)).astype(np.float32)
    f32[0, :6] = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45]
    f64 = rng.normal(1.0, 2.0, (48, 64))
    f64[0, :3] = [np.nan, 5e-324, 1.0000000001]
    for d in (mm, f32, f64, np.asfortranarray(mm), f32[::2, ::3]):
        with np.errstate(over="ignore"):
            ref = reference(d)
        got = depth_to_metres(d)
        assert got.dtype == np.float32 and got.shape == d.shape
        np.testing.assert_array_equal(got, ref)


@njit(cache=False)
def _cells_any_triangle_meets(tris, lo, vs, i0, shape, h):
    """Reference: every cell of the box against every triangle (tris (T, 3, 3) posed), separating axes."""
    out = np.zeros(shape, np.bool_)
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                cx = lo[0] + (i + i0[0] + 0.5) * vs
                cy = lo[1] + (j + i0[1] + 0.5) * vs
                cz = lo[2] + (k + i0[2] + 0.5) * vs
                for t in range(tris.shape[0]):
                    w = tris[t]
                    if _tri_cube(w[0, 0] - cx, w[0, 1] - cy, w[0, 2] - cz, w[1, 0] - cx, w[1, 1] - cy, w[1, 2] - cz,
                                 w[2, 0] - cx, w[2, 1] - cy, w[2, 2] - cz, h):
                        out[i, j, k] = True
                        break
    return out


@pytest.mark.parametrize("key", ["r_gripper_l_finger@envelope", "right_lower_shoulder", "r_gripper_r_finger"])
def test_body_cells_are_every_cell_a_triangle_meets_and_the_cells_they_enclose(key):
    """carve.body_cells (vertex cells marked untested, the rest of each triangle's box tested) is the plain
    rule: every cell of the box tested against every triangle, then SciPy's hole fill, at random poses and
    at poses where the body crosses the grid's edge."""
    r = robot()
    mesh = r.body_meshes[key]
    rng = np.random.default_rng(len(key))
    lo, vs = np.array([-1.41, -1.7, -0.95]), 0.03
    dims = np.array([110, 100, 82])
    for n in range(4):
        rot = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        pose = np.eye(4)
        pose[:3, :3] = rot
        # inside the grid, then straddling its low corner (cells clipped away on two faces)
        pose[:3, 3] = lo + (rng.uniform(0.3, 2.5, 3) if n < 3 else np.array([0.01, 0.02, 0.5]))
        got = carve.body_cells(r, key, pose, lo, vs, dims)
        assert got is not None
        i0, cells = got
        tris = (np.asarray(mesh.vertices, np.float64) @ rot.T + pose[:3, 3])[np.asarray(mesh.faces)]
        ref = _cells_any_triangle_meets(tris, lo, vs, i0, cells.shape, 0.5 * vs + carve.SLACK)
        ref = ndimage.binary_fill_holes(ref)
        np.testing.assert_array_equal(cells, ref)
        assert ref.sum() > 2


def test_release_skipping_far_bodies_is_the_full_carve():
    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    lo, vs = np.array([-1.41, -1.7, -0.95]), 0.03
    dims = np.ceil((np.array([1.9, 1.3, 1.5]) - lo) / vs).astype(np.int64)
    # the reference: every body's own cells, each body on its own (no skipping, no cache)
    full = np.zeros(tuple(dims), bool)
    for b in bodies:
        got = carve.body_cells(r, b.key, b.pose, lo, vs, dims)
        if got is not None:
            i0, c = got
            full[tuple(slice(int(a), int(a) + n) for a, n in zip(i0, c.shape))] |= c
    idx = np.argwhere(full)
    rng = np.random.default_rng(8)
    # hidden voxels: some the planned arm's wrist fills, and many far from the robot
    wrist = next(b for b in bodies if b.key == "right_wrist")
    near_wrist = idx[np.linalg.norm(lo + (idx + 0.5) * vs - wrist.pose[:3, 3], axis=1) < 0.06]
    far = rng.integers(0, dims, (3000, 3))
    cells = np.concatenate([near_wrist, far])
    centres = lo + (cells + 0.5) * vs
    got = carve.release(bodies, centres, lo, vs, dims)
    np.testing.assert_array_equal(got, full[cells[:, 0], cells[:, 1], cells[:, 2]])
    assert len(near_wrist) and got[: len(near_wrist)].all()


def test_robot_cells_shared_with_an_idle_pool_are_the_cells_worked_out_alone(monkeypatch):
    """carve.robot_cells(..., pool=): the moving bodies an idle pool takes and those this thread works out
    (from the last) make the same cells as one thread alone, with and without ``wanted``."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    moving = [b for b in bodies if b.moving]
    lo, vs = np.array([-1.41, -1.7, -0.95]), 0.03
    dims = np.ceil((np.array([1.9, 1.3, 1.5]) - lo) / vs).astype(np.int64)
    alone = carve.robot_cells(moving, lo, vs, dims)
    wanted = carve.robot_cells(moving[-1:], lo, vs, dims)  # the hand's cells: bodies far from it are skipped
    alone_wanted = carve.robot_cells(moving, lo, vs, dims, wanted)
    body_cells, ran_on = carve.body_cells, []

    def slow_here(*args, **kwargs):  # this thread is slow: the idle pool surely takes the first bodies
        ran_on.append(threading.current_thread() is threading.main_thread())
        if ran_on[-1]:
            threading.Event().wait(0.05)
        return body_cells(*args, **kwargs)

    monkeypatch.setattr(carve, "body_cells", slow_here)
    with ThreadPoolExecutor(1) as pool:
        pool.submit(int).result()  # its thread started
        np.testing.assert_array_equal(carve.robot_cells(moving, lo, vs, dims, pool=pool), alone)
        assert any(ran_on) and not all(ran_on), "the work was not shared"
        np.testing.assert_array_equal(carve.robot_cells(moving, lo, vs, dims, wanted, pool), alone_wanted)
    assert alone.any() and alone_wanted.any() and alone_wanted.sum() < alone.sum()


def test_robot_cells_with_bodies_worked_out_early_are_the_cells_worked_out_at_once():
    """carve.early_cells works out the moving bodies from the last while ``busy()``; robot_cells(..., ready=)
    marks those as they are and works out the rest: the same cells, with and without ``wanted``."""
    r = robot()
    _, bodies = _robot_bodies(r, REACHING)
    moving = [b for b in bodies if b.moving]
    lo, vs = np.array([-1.41, -1.7, -0.95]), 0.03
    dims = np.ceil((np.array([1.9, 1.3, 1.5]) - lo) / vs).astype(np.int64)
    wanted = carve.robot_cells(moving[-1:], lo, vs, dims)
    for mask in (None, wanted):
        at_once = carve.robot_cells(moving, lo, vs, dims, mask)
        for budget in (0, 3, len(moving) + 1):
            calls = iter(range(budget + 1))
            ready = carve.early_cells(moving, lo, vs, dims, lambda: next(calls) < budget)
            assert sorted(ready) == list(range(len(moving)))[len(moving) - min(budget, len(moving)):]
            np.testing.assert_array_equal(carve.robot_cells(moving, lo, vs, dims, mask, ready=ready), at_once)


def test_the_static_bodies_shadow_kept_with_their_image_is_the_shadow_drawn_afresh():
    world = World(seed=3)
    r = robot()
    depth = render_depth_only(world, r, REACHING, SMALL)
    settings = PerceptionSettings()
    clear_render_cache()
    fresh = perceive(depth, SMALL, r, REACHING, settings)
    again = perceive(depth, SMALL, r, REACHING, settings)
    assert not fresh.stats["static_cache_hit"] and again.stats["static_cache_hit"]
    np.testing.assert_array_equal(fresh.occupancy.centers, again.occupancy.centers)
    np.testing.assert_array_equal(fresh.hidden, again.hidden)
    assert fresh.stats["voxels_robot_shadow"] == again.stats["voxels_robot_shadow"] > 0
    # other settings on the same cached image get their own shadow, not the kept one
    from dataclasses import replace

    deeper = replace(settings, shadow_depth=0.6)
    kept = perceive(depth, SMALL, r, REACHING, deeper)
    clear_render_cache()
    drawn = perceive(depth, SMALL, r, REACHING, deeper)
    assert kept.stats["static_cache_hit"] and not drawn.stats["static_cache_hit"]
    np.testing.assert_array_equal(kept.occupancy.centers, drawn.occupancy.centers)
    assert kept.stats["voxels_robot_shadow"] == drawn.stats["voxels_robot_shadow"] > fresh.stats["voxels_robot_shadow"]


def _within_blocks_reference(occupied, reach, vs, block=4):
    """frustum.within as first written: numpy block reduction, SciPy's EDT, np.repeat back up."""
    shape = np.asarray(occupied.shape)
    nb = -(-shape // block)
    pad = np.zeros(tuple(nb * block), np.bool_)
    pad[: shape[0], : shape[1], : shape[2]] = occupied
    coarse = pad.reshape(nb[0], block, nb[1], block, nb[2], block).any(axis=(1, 3, 5))
    if not coarse.any():
        return np.zeros(occupied.shape, np.bool_)
    cell = block * vs
    near = ndimage.distance_transform_edt(~coarse) * cell <= reach + cell * np.sqrt(3.0)
    full = np.repeat(np.repeat(np.repeat(near, block, 0), block, 1), block, 2)
    return full[: shape[0], : shape[1], : shape[2]]


@pytest.mark.parametrize("shape", [(111, 100, 82), (13, 7, 5), (4, 4, 4)])
def test_border_reach_on_blocks_is_the_numpy_formulation(shape):
    from service import frustum

    rng = np.random.default_rng(shape[0])
    for density in (0.0, 5e-5, 0.01):
        seen = rng.random(shape) < density
        for reach in (0.9, 0.1, 0.0):
            np.testing.assert_array_equal(frustum.within(seen, reach, 0.03),
                                          _within_blocks_reference(seen, reach, 0.03))


@njit(cache=False)
def _segments_reference(starts, ends, lo, vs, dims, out):
    """The 3-D DDA as first written (arrays per segment, the axis picked by index): the reference."""
    for n in range(starts.shape[0]):
        p = np.empty(3)
        d = np.empty(3)
        for a in range(3):
            p[a] = (starts[n, a] - lo[a]) / vs
            d[a] = (ends[n, a] - lo[a]) / vs - p[a]
        t0, t1 = 0.0, 1.0
        for a in range(3):
            if d[a] == 0.0:
                if p[a] < 0.0 or p[a] >= dims[a]:
                    t1 = -1.0
            else:
                ta, tb = (0.0 - p[a]) / d[a], (dims[a] - p[a]) / d[a]
                if ta > tb:
                    ta, tb = tb, ta
                t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            continue
        cell = np.empty(3, np.int64)
        step = np.empty(3, np.int64)
        tmax = np.empty(3)
        tdelta = np.empty(3)
        for a in range(3):
            x = p[a] + d[a] * t0
            c = min(max(int(np.floor(x)), 0), dims[a] - 1)
            cell[a] = c
            if d[a] > 0.0:
                step[a], tmax[a], tdelta[a] = 1, t0 + (c + 1 - x) / d[a], 1.0 / d[a]
            elif d[a] < 0.0:
                step[a], tmax[a], tdelta[a] = -1, t0 + (c - x) / d[a], -1.0 / d[a]
            else:
                step[a], tmax[a], tdelta[a] = 0, np.inf, np.inf
        while True:
            out[cell[0], cell[1], cell[2]] = True
            a = 0
            if tmax[1] < tmax[a]:
                a = 1
            if tmax[2] < tmax[a]:
                a = 2
            if tmax[a] > t1:
                break
            cell[a] += step[a]
            if cell[a] < 0 or cell[a] >= dims[a]:
                break
            tmax[a] += tdelta[a]


def test_segment_walk_marks_the_cells_of_the_plain_dda():
    from service.perception import _mark_segments

    rng = np.random.default_rng(9)
    lo, dims = np.array([-1.41, -1.7, -0.95]), np.array([111, 100, 82])
    for _ in range(5):
        n = 3000
        starts = rng.uniform(-2.5, 2.5, (n, 3))
        ends = starts + rng.normal(size=(n, 3)) * rng.uniform(0.01, 2.0)
        k = n // 4  # segments along a lattice plane, and end points on lattice nodes (ties between axes)
        ends[:k, 1] = starts[:k, 1]
        starts[k:2 * k] = lo + np.round((starts[k:2 * k] - lo) / 0.03) * 0.03
        ends[k:2 * k] = lo + np.round((ends[k:2 * k] - lo) / 0.03) * 0.03
        got, ref = np.zeros(tuple(dims), bool), np.zeros(tuple(dims), bool)
        _mark_segments(starts, ends, lo, 0.03, dims, got)
        _segments_reference(starts, ends, lo, 0.03, dims, ref)
        np.testing.assert_array_equal(got, ref)
        assert ref.any()
