"""Re-projection of an RGB-D frame into another camera (the model card's canonical one) with a z-buffer.

The generator was trained on what one camera sees. A real installation's
camera stands elsewhere, so before encoding, the frame's point cloud is drawn
into the canonical (training) camera: every mount then yields that camera's
view of the same scene, with holes (depth 0, RGB 0) where the real camera saw
nothing the canonical one would see.

``reproject(rgb, depth_m, camera, target, width, height)`` -> (rgb (h, w, 3)
float32 0..255, depth (h, w) float32 metres along the target's optical axis,
0 = hole). ``target`` is any :class:`service.camera.Camera`; its intrinsics
are rescaled to the output size (width x height, the model's 32 x 32 input
or a small multiple of it), so only the pose and the field of view matter.

Only a strided subset of the source pixels is used: about ``oversample``
samples per output cell along each axis when both cameras see the scene at
the same scale (640 x 480 into 64 x 64: every 5th column, every 3rd row,
~20k points). Each sample is a square patch of the surface (its footprint is
``stride`` source pixels wide at its depth), splatted onto every output cell
the patch covers in the target, so a surface seen obliquely or from closer
still occludes what lies behind it; the nearest sample wins each cell (z-buffer)
and brings its colour. A sample stands for the pixel at its position, no
averaging, so depth keeps sharp edges. Pixel (u, v) is read at its centre
(u + 0.5, v + 0.5), as ``trainer.render`` and ``service.selfmask`` do.

Where a surface the canonical camera would see in front of a cell's point
was hidden from the real camera (it lies up to ``OBJECT_DEPTH`` behind a
surface that camera saw), the cell is a hole too, instead of showing what
lies behind it (``carve_unseen``; a person seen from the side would otherwise
let the canonical view look through their chest at the robot behind).

Pure functions over arrays; the kernels are numba (compiled once, cached on
disk). Cost on this project's machine (one core, 640 x 480 into 64 x 64):
~0.5 ms from the training pose, ~1.7 ms from another mount (the carving).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numba import njit

from .camera import Camera

#: Samples per output cell along each axis (at equal scale) taken from the source frame.
OVERSAMPLE: Final = 2
#: Largest splat half-width in output cells (a very near point must not paint the whole image).
MAX_SPLAT: Final = 3
#: Points nearer than this to the target's optical centre (metres, along its axis) are dropped.
NEAR: Final = 0.05
#: Step (metres) along the target's rays when looking for space the source camera did not see.
RAY_STEP: Final = 0.05
#: A point counts as hidden from the source when it lies beyond the seen surface by more than
#: a + b z^2 metres (z the seen depth): 3 sigma of a RealSense-like sensor's noise plus 2 cm.
SHADOW_MARGIN: Final = (0.02, 0.0066)
#: How deep behind a seen surface its object may reach (metres): perception's ``shadow_depth``.
OBJECT_DEPTH: Final = 0.32


class ReprojectError(ValueError):
    """Bad input to the re-projection (shapes, sizes, a camera that is not a Camera)."""


def scaled_intrinsics(camera: Camera, width: int, height: int) -> np.ndarray:
    """K (3, 3) of ``camera``'s field of view at another image size (width x height pixels)."""
    k = np.array(camera.k, dtype=np.float64)
    sx, sy = width / camera.width, height / camera.height
    k[0, 0] *= sx
    k[0, 2] *= sx
    k[1, 1] *= sy
    k[1, 2] *= sy
    return k


def sample_strides(camera: Camera, width: int, height: int, oversample: int = OVERSAMPLE) -> tuple[int, int]:
    """(column stride, row stride) of the source pixels: ~``oversample`` samples per output cell and axis."""
    su = max(1, int(camera.width // (oversample * width)))
    sv = max(1, int(camera.height // (oversample * height)))
    return su, sv


@njit(cache=True, nogil=True, error_model="numpy")
def _splat(depth, rgb, su, sv, m, fxs, fys, cxs, cys, fxt, fyt, cxt, cyt, near, max_splat, zbuf, cbuf):
    """z-buffer every strided source sample into zbuf (h, w) / cbuf (h, w, 3); zbuf starts at inf."""
    h_s, w_s = depth.shape
    h_t, w_t = zbuf.shape
    for v in range(sv // 2, h_s, sv):
        for u in range(su // 2, w_s, su):
            z = depth[v, u]
            if not (z > 0.0) or not math.isfinite(z):
                continue
            xs = (u + 0.5 - cxs) / fxs * z
            ys = (v + 0.5 - cys) / fys * z
            X = m[0, 0] * xs + m[0, 1] * ys + m[0, 2] * z + m[0, 3]
            Y = m[1, 0] * xs + m[1, 1] * ys + m[1, 2] * z + m[1, 3]
            Z = m[2, 0] * xs + m[2, 1] * ys + m[2, 2] * z + m[2, 3]
            if Z < near:
                continue
            ut = fxt * X / Z + cxt
            vt = fyt * Y / Z + cyt
            # The sample's patch (su x sv source pixels at depth z) seen from the target.
            hx = min(0.5 * su * z / fxs * fxt / Z, max_splat)
            hy = min(0.5 * sv * z / fys * fyt / Z, max_splat)
            u0 = int(math.floor(ut - hx + 0.5))
            u1 = int(math.floor(ut + hx - 0.5))
            v0 = int(math.floor(vt - hy + 0.5))
            v1 = int(math.floor(vt + hy - 0.5))
            if u1 < u0:  # smaller than a cell: the cell holding its centre
                u0 = int(math.floor(ut))
                u1 = u0
            if v1 < v0:
                v0 = int(math.floor(vt))
                v1 = v0
            if u1 < 0 or v1 < 0 or u0 >= w_t or v0 >= h_t:
                continue
            u0 = max(u0, 0)
            v0 = max(v0, 0)
            u1 = min(u1, w_t - 1)
            v1 = min(v1, h_t - 1)
            for b in range(v0, v1 + 1):
                for a in range(u0, u1 + 1):
                    if Z < zbuf[b, a]:
                        zbuf[b, a] = Z
                        cbuf[b, a, 0] = rgb[v, u, 0]
                        cbuf[b, a, 1] = rgb[v, u, 1]
                        cbuf[b, a, 2] = rgb[v, u, 2]


@njit(cache=True, nogil=True, error_model="numpy")
def _clip(lo, hi, a, b):
    """Narrow [lo, hi] to the s with a + b s >= 0."""
    if abs(b) < 1e-12:
        return (lo, hi) if a >= 0.0 else (1.0, 0.0)
    r = -a / b
    if b > 0.0:
        return (max(lo, r), hi)
    return (lo, min(hi, r))


@njit(cache=True, nogil=True, error_model="numpy")
def _carve_unseen(depth, mi, fxs, fys, cxs, cys, fxt, fyt, cxt, cyt, step, margin0, margin2, thickness, near, zfar,
                  zbuf):
    """Holes where the target's ray to its cell's point crosses space the source camera did not see.

    For every filled cell, points every ``step`` metres along the target ray in
    front of the cell's point are looked up in the source depth image (mi:
    target optical frame -> source's, 3 x 4); a point beyond the surface the
    source saw there (by more than margin0 + margin2 z^2, and less than
    ``thickness``) may be inside that surface's object, which the target
    would see in front of the cell's point: the cell becomes a hole (zbuf 0).
    Farther behind a surface is taken as free, as perception does (objects
    are at most ``thickness`` deep); points outside the source's view or on
    pixels without a reading are no evidence either way, so only the part of
    the ray inside the source's view frustum (near .. zfar) is marched.
    """
    h_s, w_s = depth.shape
    h_t, w_t = zbuf.shape
    ox, oy, oz = mi[0, 3], mi[1, 3], mi[2, 3]
    left, right = cxs / fxs, (w_s - cxs) / fxs
    top, bottom = cys / fys, (h_s - cys) / fys
    for b in range(h_t):
        for a in range(w_t):
            Z = zbuf[b, a]
            if not (Z > 0.0):
                continue
            xt = (a + 0.5 - cxt) / fxt * Z
            yt = (b + 0.5 - cyt) / fyt * Z
            dx = mi[0, 0] * xt + mi[0, 1] * yt + mi[0, 2] * Z
            dy = mi[1, 0] * xt + mi[1, 1] * yt + mi[1, 2] * Z
            dz = mi[2, 0] * xt + mi[2, 1] * yt + mi[2, 2] * Z
            length = math.sqrt(xt * xt + yt * yt + Z * Z)
            n = int(length / step)
            lo, hi = 0.0, 1.0 - (margin0 + margin2 * Z * Z) / length  # stay clear of the cell's own surface
            # q(s) = o + s d must lie inside the source's frustum: 6 half-spaces, each linear in s
            lo, hi = _clip(lo, hi, oz - near, dz)
            lo, hi = _clip(lo, hi, zfar - oz, -dz)
            lo, hi = _clip(lo, hi, ox + left * oz, dx + left * dz)
            lo, hi = _clip(lo, hi, right * oz - ox, right * dz - dx)
            lo, hi = _clip(lo, hi, oy + top * oz, dy + top * dz)
            lo, hi = _clip(lo, hi, bottom * oz - oy, bottom * dz - dy)
            if hi <= lo or n < 2:
                continue
            for k in range(max(1, int(math.ceil(lo * n))), min(n - 1, int(hi * n)) + 1):
                s = k / n
                qz = oz + s * dz
                if qz < near:
                    continue
                u = int(math.floor(fxs * (ox + s * dx) / qz + cxs))
                v = int(math.floor(fys * (oy + s * dy) / qz + cys))
                if u < 0 or v < 0 or u >= w_s or v >= h_s:
                    continue
                d = depth[v, u]
                if d > 0.0 and d + margin0 + margin2 * d * d < qz < d + thickness:
                    zbuf[b, a] = 0.0
                    break

def reproject(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    camera: Camera,
    target: Camera,
    width: int,
    height: int,
    *,
    oversample: int = OVERSAMPLE,
    max_splat: float = MAX_SPLAT,
    carve_unseen: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a frame's points into ``target`` at width x height.

    rgb: (H, W, 3) uint8; depth_m: (H, W) float metres along ``camera``'s
    optical axis, 0/NaN/inf = no reading; camera: the frame's camera (H, W
    must be its size); target: the camera to draw into (its field of view and
    pose; K is rescaled to width x height).
    Returns (rgb (height, width, 3) float32 0..255, depth (height, width)
    float32 metres along target's axis, 0 where no point landed (RGB 0 there)).
    Raises ReprojectError.
    """
    if not isinstance(camera, Camera) or not isinstance(target, Camera):
        raise ReprojectError("camera and target must be service.camera.Camera")
    rgb = np.asarray(rgb)
    depth = np.asarray(depth_m)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ReprojectError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ReprojectError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")
    if depth.shape != (camera.height, camera.width):
        raise ReprojectError(f"frame is {depth.shape[1]}x{depth.shape[0]} but the camera is {camera.width}x{camera.height}")
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)) and width >= 1 and height >= 1):
        raise ReprojectError(f"output size must be positive ints, got {width!r} x {height!r}")
    if oversample < 1:
        raise ReprojectError("oversample must be >= 1")
    su, sv = sample_strides(camera, int(width), int(height), int(oversample))
    kt = scaled_intrinsics(target, int(width), int(height))
    m = np.ascontiguousarray((np.linalg.inv(target.pose) @ camera.pose)[:3])  # source optical frame -> target's
    zbuf = np.full((int(height), int(width)), np.inf, np.float32)
    cbuf = np.zeros((int(height), int(width), 3), np.float32)
    ks = camera.k
    _splat(np.ascontiguousarray(depth, dtype=np.float32), np.ascontiguousarray(rgb), su, sv, m,
           ks[0, 0], ks[1, 1], ks[0, 2], ks[1, 2], kt[0, 0], kt[1, 1], kt[0, 2], kt[1, 2],
           NEAR, float(max_splat), zbuf, cbuf)
    zbuf[~np.isfinite(zbuf)] = 0.0
    if carve_unseen and not np.array_equal(camera.pose, target.pose):
        mi = np.ascontiguousarray((np.linalg.inv(camera.pose) @ target.pose)[:3])
        # looked up on the sampled grid (every su-th column, sv-th row): small enough to stay in cache
        d32 = np.ascontiguousarray(depth[sv // 2::sv, su // 2::su], dtype=np.float32)
        seen = d32[np.isfinite(d32) & (d32 > 0)]
        if seen.size:
            zfar = float(seen.max()) + OBJECT_DEPTH
            fx, fy = ks[0, 0] / su, ks[1, 1] / sv
            cx, cy = (ks[0, 2] - su // 2 - 0.5) / su + 0.5, (ks[1, 2] - sv // 2 - 0.5) / sv + 0.5
            _carve_unseen(d32, mi, fx, fy, cx, cy, kt[0, 0], kt[1, 1], kt[0, 2], kt[1, 2],
                          RAY_STEP, SHADOW_MARGIN[0], SHADOW_MARGIN[1], OBJECT_DEPTH, NEAR, zfar, zbuf)
    cbuf[zbuf == 0.0] = 0.0
    return cbuf, zbuf


def warm_up() -> None:
    """Compile (or load from numba's disk cache) both kernels on a tiny frame, so no request pays for it
    (~0.4 s from the cache, ~2 s cold)."""
    k = np.array([[8.0, 0.0, 4.0], [0.0, 8.0, 3.0], [0.0, 0.0, 1.0]])
    src = Camera(8, 6, k, np.eye(4))
    moved = np.eye(4)
    moved[0, 3] = 0.1
    reproject(np.zeros((6, 8, 3), np.uint8), np.full((6, 8), 2.0, np.float32), src, Camera(8, 6, k, moved), 4, 4)
