"""The robot rendered into the request's camera: a z-buffer rasteriser (numba) for the image-space self-filter.

``render_depth(triangles, camera)`` draws base-frame triangles (T, 3, 3) into a
depth image (H, W) float32: z along the optical axis (camera frame z, the
quantity a REP 118 depth image holds) of the nearest surface, ``inf`` where no
triangle covers the pixel's centre. Pixel (u, v) is sampled at its centre
(u + 0.5, v + 0.5), the convention of ``perception._pixel_rays`` (and of
``trainer.render``), so a rendered depth and a measured depth of the same
surface agree at every pixel. Depth is interpolated perspective-correctly (1/z
is linear in the image). The same pass keeps the *farthest* surface too
(``render_range``): a sensor can see through a gap between a robot's covers
into the robot, and a reading between the robot's nearest and farthest surface
along a ray is consistent with the robot.

``BodyRaster`` holds per-body triangle arrays in each body's own frame, built
once (indexed: each vertex is transformed once per render); per request only
the (B, 4, 4) body poses change. ``RobotRaster`` splits the robot into bodies
that stay put between requests (cached image per camera and pose) and bodies
that move with the planned arm (drawn over the cached image).

``scale`` > 1 renders at a fixed integer fraction of the image: a (ceil(H/s),
ceil(W/s)) image with K / s, rasterised conservatively: a block is covered when
any part of a triangle may touch it, and its two planes hold the nearest and
farthest 1/z the triangle can have over the block (clamped to its vertices).
So every full-resolution pixel the robot covers lies in a covered block, at a
depth within that block's range; ``classify`` dilates the silhouette by the
requested pixels rounded up to blocks, plus one block.

Triangles with a vertex nearer than ``near`` (in front of the camera's near
plane, or behind the camera) are skipped, not clipped: the silhouette there
is smaller, so fewer pixels are dropped as "robot" (never more); depth
readings that near are below the sensor's range anyway.

Meshes need not be closed or consistently wound: no back-face culling.

Internally the z-buffer holds inverse depth, two planes per pixel: [0] the
nearest surface's 1/z (the largest; 0 = nothing) and [1] the farthest one's
(the smallest; inf = nothing). Working on 1/z needs no division per pixel, and
the pixel test is branch-free (the small triangles of robot meshes make it a
coin toss that a branch predictor loses).
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit

from .camera import Camera

NEAR = 0.05  # metres: triangles with a vertex nearer than this are skipped


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _project(verts, vbody, cam_from_body, fx, fy, cx, cy, near, scr):
    """Vertices (V, 3) in body frames -> scr (V, 3): pixel x, pixel y, 1/z; 1/z = 0 where z < near."""
    for i in range(verts.shape[0]):
        m = cam_from_body[vbody[i]]
        x0 = verts[i, 0]
        y0 = verts[i, 1]
        z0 = verts[i, 2]
        X = m[0, 0] * x0 + m[0, 1] * y0 + m[0, 2] * z0 + m[0, 3]
        Y = m[1, 0] * x0 + m[1, 1] * y0 + m[1, 2] * z0 + m[1, 3]
        Z = m[2, 0] * x0 + m[2, 1] * y0 + m[2, 2] * z0 + m[2, 3]
        if Z >= near:
            inv = 1.0 / Z
            scr[i, 0] = fx * X * inv + cx
            scr[i, 1] = fy * Y * inv + cy
            scr[i, 2] = inv
        else:
            scr[i, 0] = 0.0
            scr[i, 1] = 0.0
            scr[i, 2] = 0.0


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _raster(scr, faces, iz, cons):
    """Draw triangles (faces (F, 3) into scr, see _project) into iz (2, H, W) float64: iz[0] keeps the
    largest 1/z (nearest surface, 0 = nothing), iz[1] the smallest (farthest, inf = nothing).

    cons = 0: pixel (u, v) is covered when its centre (u + 0.5, v + 0.5) lies inside the triangle (edges
    included), at the triangle's 1/z there. cons = 0.5: conservative, a pixel is covered when its
    square may touch the triangle, with the range of 1/z over the square (clamped to the triangle's
    vertices) in the two planes."""
    h = iz.shape[1]
    w = iz.shape[2]
    for t in range(faces.shape[0]):
        i0 = faces[t, 0]
        i1 = faces[t, 1]
        i2 = faces[t, 2]
        z0 = scr[i0, 2]
        z1 = scr[i1, 2]
        z2 = scr[i2, 2]
        if z0 == 0.0 or z1 == 0.0 or z2 == 0.0:  # a vertex nearer than the near plane
            continue
        x0 = scr[i0, 0]
        x1 = scr[i1, 0]
        x2 = scr[i2, 0]
        xmin = min(x0, x1, x2)
        xmax = max(x0, x1, x2)
        if xmax < 0.5 or xmin > w - 0.5:
            continue
        u0 = max(int(math.ceil(xmin - 0.5 - cons)), 0)
        u1 = min(int(math.floor(xmax - 0.5 + cons)), w - 1)
        if u0 > u1:
            continue
        y0 = scr[i0, 1]
        y1 = scr[i1, 1]
        y2 = scr[i2, 1]
        ymin = min(y0, y1, y2)
        ymax = max(y0, y1, y2)
        if ymax < 0.5 or ymin > h - 0.5:
            continue
        v0 = max(int(math.ceil(ymin - 0.5 - cons)), 0)
        v1 = min(int(math.floor(ymax - 0.5 + cons)), h - 1)
        if v0 > v1:
            continue
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if area == 0.0:
            continue
        sgn = 1.0 if area > 0.0 else -1.0
        inv_area = 1.0 / abs(area)
        # e_k: edge function of the edge opposite vertex k (its barycentric weight times |area|),
        # >= 0 inside; a_k, b_k: its steps per pixel in u and v
        a0 = -(y2 - y1) * sgn
        b0 = (x2 - x1) * sgn
        a1 = -(y0 - y2) * sgn
        b1 = (x0 - x2) * sgn
        a2 = -(y1 - y0) * sgn
        b2 = (x1 - x0) * sgn
        px = u0 + 0.5
        py = v0 + 0.5
        r0 = a0 * (px - x1) + b0 * (py - y1)
        r1 = a1 * (px - x2) + b1 * (py - y2)
        r2 = a2 * (px - x0) + b2 * (py - y0)
        # conservative slack: how far each edge function and 1/z can move within the pixel's square
        c0 = cons * (abs(a0) + abs(b0))
        c1 = cons * (abs(a1) + abs(b1))
        c2 = cons * (abs(a2) + abs(b2))
        g = cons * (abs(a0 * z0 + a1 * z1 + a2 * z2) + abs(b0 * z0 + b1 * z1 + b2 * z2)) * inv_area
        smax = max(z0, z1, z2)
        smin = min(z0, z1, z2)
        for v in range(v0, v1 + 1):
            near_row = iz[0, v]
            far_row = iz[1, v]
            for k in range(u1 - u0 + 1):
                e0 = r0 + a0 * k
                e1 = r1 + a1 * k
                e2 = r2 + a2 * k
                s = (e0 * z0 + e1 * z1 + e2 * z2) * inv_area  # 1/z, linear in the image
                inside = (e0 + c0 >= 0.0) & (e1 + c1 >= 0.0) & (e2 + c2 >= 0.0)
                near_row[u0 + k] = max(near_row[u0 + k], min(s + g, smax) if inside else 0.0)
                far_row[u0 + k] = min(far_row[u0 + k], max(s - g, smin) if inside else np.inf)
            r0 += b0
            r1 += b1
            r2 += b2


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _raster_exact(scr, faces, iz):
    """_raster with cons = 0 (pixel centres), without the conservative terms: the full-resolution path."""
    h = iz.shape[1]
    w = iz.shape[2]
    for t in range(faces.shape[0]):
        i0 = faces[t, 0]
        i1 = faces[t, 1]
        i2 = faces[t, 2]
        z0 = scr[i0, 2]
        z1 = scr[i1, 2]
        z2 = scr[i2, 2]
        if z0 == 0.0 or z1 == 0.0 or z2 == 0.0:  # a vertex nearer than the near plane
            continue
        x0 = scr[i0, 0]
        x1 = scr[i1, 0]
        x2 = scr[i2, 0]
        xmin = min(x0, x1, x2)
        xmax = max(x0, x1, x2)
        if xmax < 0.5 or xmin > w - 0.5:
            continue
        u0 = max(int(math.ceil(xmin - 0.5)), 0)
        u1 = min(int(math.floor(xmax - 0.5)), w - 1)
        if u0 > u1:
            continue
        y0 = scr[i0, 1]
        y1 = scr[i1, 1]
        y2 = scr[i2, 1]
        ymin = min(y0, y1, y2)
        ymax = max(y0, y1, y2)
        if ymax < 0.5 or ymin > h - 0.5:
            continue
        v0 = max(int(math.ceil(ymin - 0.5)), 0)
        v1 = min(int(math.floor(ymax - 0.5)), h - 1)
        if v0 > v1:
            continue
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if area == 0.0:
            continue
        sgn = 1.0 if area > 0.0 else -1.0
        inv_area = 1.0 / abs(area)
        # e_k: edge function of the edge opposite vertex k (its barycentric weight times |area|),
        # >= 0 inside; a_k, b_k: its steps per pixel in u and v
        a0 = -(y2 - y1) * sgn
        b0 = (x2 - x1) * sgn
        a1 = -(y0 - y2) * sgn
        b1 = (x0 - x2) * sgn
        a2 = -(y1 - y0) * sgn
        b2 = (x1 - x0) * sgn
        px = u0 + 0.5
        py = v0 + 0.5
        r0 = a0 * (px - x1) + b0 * (py - y1)
        r1 = a1 * (px - x2) + b1 * (py - y2)
        r2 = a2 * (px - x0) + b2 * (py - y0)
        wide = u1 - u0 >= 8  # wide triangles: solve each row's covered span instead of testing the whole box
        for v in range(v0, v1 + 1):
            near_row = iz[0, v]
            far_row = iz[1, v]
            k0 = 0
            k1 = u1 - u0
            if wide:
                k0, k1 = _span(r0, a0, k0, k1)
                k0, k1 = _span(r1, a1, k0, k1)
                k0, k1 = _span(r2, a2, k0, k1)
            # 1/z is linear in the image: s = s_row + ds * k; inside where all three edge functions are >= 0
            s_row = (r0 * z0 + r1 * z1 + r2 * z2) * inv_area
            ds = (a0 * z0 + a1 * z1 + a2 * z2) * inv_area
            for k in range(k0, k1 + 1):
                inside = (r0 + a0 * k >= 0.0) & (r1 + a1 * k >= 0.0) & (r2 + a2 * k >= 0.0)
                s = s_row + ds * k
                near_row[u0 + k] = max(near_row[u0 + k], s if inside else 0.0)
                far_row[u0 + k] = min(far_row[u0 + k], s if inside else np.inf)
            r0 += b0
            r1 += b1
            r2 += b2


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy", inline="always")
def _span(r, a, k0, k1):
    """Narrow [k0, k1] towards the k where r + a * k >= 0, keeping a pixel of slack each side (every pixel
    left in is still tested exactly)."""
    if a > 0.0:
        k0 = max(k0, int(math.floor(-r / a)) - 1)
    elif a < 0.0:
        k1 = min(k1, int(math.ceil(r / -a)) + 1)
    elif r < 0.0:
        k1 = k0 - 1
    return k0, k1


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _to_depth(iz, near, far):
    """Inverse depth (2, H, W) -> near, far (H, W) float32 depth (inf = nothing)."""
    h = iz.shape[1]
    w = iz.shape[2]
    for v in range(h):
        for u in range(w):
            s = iz[0, v, u]
            near[v, u] = np.float32(1.0 / s) if s > 0.0 else np.float32(np.inf)
            s = iz[1, v, u]
            far[v, u] = np.float32(1.0 / s) if s < np.inf else np.float32(np.inf)


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _classify(znear, zfar, scale, radius, z, stride, rows, cols, base, sigmas, coeff, robot, own, zsurf):
    """Per strided pixel (row-major over rows x cols; pixel (i*stride, j*stride)) of the measured depth z
    (NaN = no reading), with the window of rendered blocks within ``radius`` of its block (the dilated
    silhouette): robot = the window holds robot and z lies within the depth band [zmin - m, zmax + m],
    zmin the nearest rendered surface in the window, zmax the farthest, m = base + sigmas*coeff*z^2;
    own = the pixel's own block holds robot; zsurf = the nearest rendered depth there if own, else the
    window's nearest (inf outside the dilated silhouette). Separable: window rows first, then
    columns, both only inside the silhouette's bounding box."""
    hb, wb = znear.shape
    rmin, rmax, cmin, cmax = hb, -1, wb, -1
    for rr in range(hb):
        for cc in range(wb):
            if znear[rr, cc] != np.inf:
                if rr < rmin:
                    rmin = rr
                rmax = rr
                if cc < cmin:
                    cmin = cc
                if cc > cmax:
                    cmax = cc
    for n in range(rows * cols):
        robot[n] = False
        own[n] = False
        zsurf[n] = np.inf
    if rmax < 0:
        return
    # horizontal pass: per rendered row, nearest/farthest over the window around each strided column's block
    hmin = np.full((rmax - rmin + 1, cols), np.inf)
    hmax = np.full((rmax - rmin + 1, cols), -np.inf)
    jlo, jhi = cols, -1  # the strided columns whose window meets the silhouette's box (a run of them)
    for j in range(cols):
        bu = (j * stride) // scale
        c0 = max(bu - radius, cmin)
        c1 = min(bu + radius, cmax)
        if c0 > c1:
            continue
        jlo = min(jlo, j)
        jhi = j
        for rr in range(rmin, rmax + 1):
            lo = np.inf
            hi = -np.inf
            for cc in range(c0, c1 + 1):
                d = znear[rr, cc]
                if d != np.inf:
                    lo = min(lo, d)
                    hi = max(hi, zfar[rr, cc])
            hmin[rr - rmin, j] = lo
            hmax[rr - rmin, j] = hi
    for i in range(rows):
        bv = (i * stride) // scale
        r0 = max(bv - radius, rmin)
        r1 = min(bv + radius, rmax)
        if r0 > r1:
            continue
        for j in range(jlo, jhi + 1):  # elsewhere the window holds no robot: nothing to mark
            zmin = np.inf
            zmax = -np.inf
            for rr in range(r0 - rmin, r1 - rmin + 1):
                zmin = min(zmin, hmin[rr, j])
                zmax = max(zmax, hmax[rr, j])
            if zmin == np.inf:
                continue
            n = i * cols + j
            d = znear[bv, (j * stride) // scale]
            own[n] = d != np.inf
            zsurf[n] = d if d != np.inf else zmin
            zz = np.float64(z[n])
            if zz == zz:  # not NaN: a reading
                m = base + sigmas * coeff * zz * zz
                robot[n] = (zz >= zmin - m) and (zz <= zmax + m)


def _check_triangles(triangles: np.ndarray) -> np.ndarray:
    t = np.asarray(triangles)
    if t.ndim != 3 or t.shape[1:] != (3, 3):
        raise ValueError(f"triangles must be (T, 3, 3), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("triangles must be finite")
    return np.ascontiguousarray(t, np.float64)


def indexed(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, 3) triangles -> (vertices (V, 3) float64, faces (T, 3) int32) with shared corners merged."""
    t = _check_triangles(triangles)
    verts, inv = np.unique(t.reshape(-1, 3), axis=0, return_inverse=True)
    return np.ascontiguousarray(verts), np.ascontiguousarray(inv.reshape(-1, 3), np.int32)


def _image(camera: Camera, scale: int) -> tuple[tuple[int, int], float, float, float, float]:
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    s = int(scale)
    h, w = -(-camera.height // s), -(-camera.width // s)
    k = camera.k
    return (h, w), k[0, 0] / s, k[1, 1] / s, k[0, 2] / s, k[1, 2] / s


def _draw(scr: np.ndarray, faces: np.ndarray, iz: np.ndarray, scale: int) -> None:
    """Full resolution samples pixel centres; a fraction rasterises conservatively (half a block)."""
    if int(scale) == 1:
        _raster_exact(scr, faces, iz)
    else:
        _raster(scr, faces, iz, 0.5)


def _empty(shape: tuple[int, int]) -> np.ndarray:
    iz = np.empty((2,) + tuple(shape))
    iz[0] = 0.0
    iz[1] = np.inf
    return iz


def to_depth(iz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-depth buffer (2, H, W) -> (nearest, farthest) depth (H, W) float32, inf = nothing."""
    near = np.empty(iz.shape[1:], np.float32)
    far = np.empty(iz.shape[1:], np.float32)
    _to_depth(iz, near, far)
    return near, far


class BodyRaster:
    """Triangles of several bodies, each in its own frame; ``render(poses, camera)`` draws them posed.

    bodies: sequence of (T_b, 3, 3) triangle arrays in the bodies' frames. Kept once,
    indexed (shared corners merged, so each vertex is transformed once per render),
    with a body index per vertex; per request only the poses change.
    """

    def __init__(self, bodies):
        verts, faces, vbody = [], [], []
        offset = 0
        for i, b in enumerate(bodies):
            v, f = indexed(b)
            verts.append(v)
            faces.append(f + offset)
            vbody.append(np.full(len(v), i, np.int32))
            offset += len(v)
        if not verts:
            raise ValueError("BodyRaster needs at least one body")
        self.n_bodies = len(verts)
        self.vertices = np.ascontiguousarray(np.concatenate(verts))
        self.faces = np.ascontiguousarray(np.concatenate(faces), np.int32)
        self.vertex_body = np.concatenate(vbody)
        for a in (self.vertices, self.faces, self.vertex_body):
            a.setflags(write=False)

    def __len__(self) -> int:
        return len(self.faces)

    def render(self, poses: np.ndarray, camera: Camera, scale: int = 1, near: float = NEAR) -> np.ndarray:
        """poses (B, 4, 4): each body's frame in the base frame -> nearest depth, as ``render_depth``."""
        return to_depth(self.render_inverse(poses, camera, scale, near))[0]

    def render_inverse(self, poses: np.ndarray, camera: Camera, scale: int = 1, near: float = NEAR,
                       under: np.ndarray | None = None) -> np.ndarray:
        """The inverse-depth buffer (2, H', W') (see the module doc), drawn over a copy of ``under`` when given."""
        poses = np.asarray(poses, np.float64)
        if poses.shape != (self.n_bodies, 4, 4):
            raise ValueError(f"poses must be ({self.n_bodies}, 4, 4), got {poses.shape}")
        shape, fx, fy, cx, cy = _image(camera, scale)
        if under is not None and under.shape != (2,) + shape:
            raise ValueError(f"under is {under.shape}, the image {(2,) + shape}")
        cam_from_body = np.ascontiguousarray((np.linalg.inv(camera.pose) @ poses)[:, :3, :])
        scr = np.empty((len(self.vertices), 3))
        _project(self.vertices, self.vertex_body, cam_from_body, fx, fy, cx, cy, float(near), scr)
        iz = _empty(shape) if under is None else under.copy()
        _draw(scr, self.faces, iz, scale)
        return iz


def render_range(triangles: np.ndarray, camera: Camera, scale: int = 1,
                 near: float = NEAR) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame triangles (T, 3, 3) -> (nearest, farthest) depth (ceil(H/scale), ceil(W/scale)) float32,
    inf = no triangle."""
    tris = _check_triangles(triangles)
    shape, fx, fy, cx, cy = _image(camera, scale)
    verts = np.ascontiguousarray(tris.reshape(-1, 3))
    faces = np.arange(len(verts), dtype=np.int32).reshape(-1, 3)
    cam_from_base = np.ascontiguousarray(np.linalg.inv(camera.pose)[None, :3, :])
    scr = np.empty((len(verts), 3))
    _project(verts, np.zeros(len(verts), np.int32), cam_from_base, fx, fy, cx, cy, float(near), scr)
    iz = _empty(shape)
    _draw(scr, faces, iz, scale)
    return to_depth(iz)


def render_depth(triangles: np.ndarray, camera: Camera, scale: int = 1, near: float = NEAR) -> np.ndarray:
    """Base-frame triangles (T, 3, 3) -> depth (ceil(H/scale), ceil(W/scale)) float32 of the nearest
    surface, inf = no triangle."""
    return render_range(triangles, camera, scale, near)[0]


class RobotRaster:
    """The whole robot: bodies that stay put between requests (torso, pedestal, head, the left arm) and
    bodies that move with the planned arm, each as triangles in its own frame.

    ``render(static_poses, moving_poses, camera)`` -> RobotImage. The static bodies' image is cached
    per camera, scale and static poses (the last ``cache_size``), so a request from the installed
    camera with the same torso, head and left arm draws only the moving bodies over it. Thread-safe.
    """

    def __init__(self, static, moving, cache_size: int = 4):
        self.static = BodyRaster(static) if len(static) else None
        self.moving = BodyRaster(moving) if len(moving) else None
        self._cache: dict = {}
        self._cache_size = int(cache_size)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return (len(self.static) if self.static else 0) + (len(self.moving) if self.moving else 0)

    def render(self, static_poses, moving_poses, camera: Camera, scale: int = 1, near: float = NEAR) -> "RobotImage":
        shape = _image(camera, scale)[0]
        under = None
        hit = False
        memo: dict = {}
        if self.static is not None:
            sp = np.ascontiguousarray(static_poses, np.float64)
            key = (camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes(), int(scale), float(near),
                   sp.tobytes())
            with self._lock:
                under, memo = self._cache.get(key, (None, memo))
            hit = under is not None
            if under is None:
                under = self.static.render_inverse(sp, camera, scale, near)
                under.setflags(write=False)
                with self._lock:
                    self._cache[key] = under, memo
                    while len(self._cache) > self._cache_size:
                        self._cache.pop(next(iter(self._cache)))
        if self.moving is not None:
            iz = self.moving.render_inverse(moving_poses, camera, scale, near, under)
        else:
            iz = _empty(shape) if under is None else under
        return RobotImage(iz, under, hit, memo)

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()


class RobotImage:
    """A rendered robot: ``near``/``far`` depth (H', W') float32 of every body (inf = none),
    ``static_near`` of the static bodies alone (None without any), ``static_cached``, and ``static_memo``:
    a dict that lives as long as the static bodies' cached image (same camera, same static poses), where
    callers keep what they derive from that image alone."""

    def __init__(self, iz: np.ndarray, static_iz: np.ndarray | None, static_cached: bool,
                 static_memo: dict | None = None):
        self.near, self.far = to_depth(iz)
        self._static_iz = static_iz
        self.static_cached = static_cached
        self.static_memo = {} if static_memo is None else static_memo

    @property
    def static_near(self) -> np.ndarray | None:
        return None if self._static_iz is None else to_depth(self._static_iz)[0]


def dilation_blocks(dilate_px: int, scale: int) -> int:
    """Window radius in rendered blocks for a silhouette dilation of ``dilate_px`` full-resolution pixels:
    rounded up to whole blocks, plus one block at a fraction (a pixel on a block's edge has neighbours
    within ``dilate_px`` in the next block but one)."""
    if scale == 1:
        return int(dilate_px)
    return int(-(-int(dilate_px) // int(scale))) + 1


def classify(znear: np.ndarray, zfar: np.ndarray, scale: int, dilate_px: int, z_strided: np.ndarray, stride: int,
             base: float, sigmas: float, coeff: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot pixels of a strided depth grid against a rendered robot (nearest and farthest depth).

    z_strided: (rows, cols) measured depth at pixels (i*stride, j*stride), NaN = none.
    Returns flat (rows*cols,) arrays: robot (bool: inside the dilated silhouette and within
    the depth band), own (bool: inside the undilated silhouette), zsurf (float32: the nearest
    rendered robot depth at the pixel, or for the dilated rim the nearest one in its window;
    inf outside the dilated silhouette).
    """
    if znear.shape != zfar.shape:
        raise ValueError("znear and zfar must have the same shape")
    rows, cols = z_strided.shape
    n = rows * cols
    robot = np.zeros(n, np.bool_)
    own = np.zeros(n, np.bool_)
    zsurf = np.empty(n, np.float32)
    z = np.ascontiguousarray(z_strided).reshape(-1)  # float32 or float64 as given: each reading is widened
    _classify(np.ascontiguousarray(znear, np.float32), np.ascontiguousarray(zfar, np.float32), int(scale),
              dilation_blocks(dilate_px, scale), z, int(stride), rows, cols, float(base), float(sigmas),
              float(coeff), robot, own, zsurf)
    return robot, own, zsurf
