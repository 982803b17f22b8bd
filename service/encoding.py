"""The train/serve contract: RGB-D+ tensor, exemplar matrix <-> joints, forward diffusion.

Everything the generator sees or produces passes through this module, in the
trainer and in the service alike, so the two can never disagree about pixels,
scaling or channel layout.

Layout of the RGB-D+ image ``y0``: (5, 32, 32) float32 in [0, 1]
  channel 0..2  RGB resized to 32x32 (area average), divided by 255
  channel 3     depth in metres, invalid readings dropped before averaging,
                mapped linearly from [depth_min, depth_max] to [0, 1]; pixels
                with no valid reading are 0 (as a RealSense reports them)
  channel 4     the condition: start (7) and goal (7) scaled to [0, 1] by the
                joint limits, written first in row-major order, the remaining
                1010 cells hold the sinusoidal positional encoding of Vaswani
                et al. (row = position, column = dimension), mapped to [0, 1].

Exemplar matrix: (K, 7) float32 in [0, 1], one row per affinity-propagation
exemplar of the shortest path, in path order, scaled by the joint limits.

Camera invariance (:func:`encode_frame`, what trainer and service call): the
frame's points are first re-projected into the model card's canonical
(training) camera with a z-buffer (``service.reproject``) at
``REPROJECT_FACTOR`` x 32 pixels a side, then averaged to 32 x 32 over the
cells that received a point (RGB and depth alike; a cell with none is 0 in
all four channels). Every camera mount thus yields the canonical view of the
scene, with holes where the real camera saw nothing. The robot's own pixels
are kept: the trainer's frames show the robot at the start state too, and the
start state is already in channel 4, so they carry no information the model
could be misled by (the self-filter is for the occupancy, not for this).
:func:`encode_rgbd` is the paper's direct encoding (no re-projection), kept
for frames that already come from the canonical camera and for models whose
card has no camera.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from .camera import Camera
from .reproject import ReprojectError, reproject

IMAGE_SIZE: Final = 32
CHANNELS: Final = 5
N_JOINTS: Final = 7
CONDITION_LENGTH: Final = 2 * N_JOINTS
# Rows K of the exemplar matrix (the generator's output is K x 7).
EXEMPLAR_ROWS: Final = 16

# Forward-diffusion schedule (DDPM linear betas).  Only the first
# ``DIFFUSION_T_MAX`` steps are used: beyond that the condition channel drowns
# in noise and the generator can no longer tell start from goal.
DIFFUSION_STEPS: Final = 1000
DIFFUSION_BETA_START: Final = 1e-4
DIFFUSION_BETA_END: Final = 0.02
DIFFUSION_T_MAX: Final = 100
# Side of the re-projection's z-buffer as a multiple of IMAGE_SIZE (then averaged down).
REPROJECT_FACTOR: Final = 2


class EncodingError(ValueError):
    """An input cannot be encoded (wrong shape, NaN, empty image...)."""


def _check_finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise EncodingError(f"{name} contains NaN or infinite values")


def scale_joints(q: np.ndarray, joint_limits: np.ndarray) -> np.ndarray:
    """Joint angles -> [0, 1] by the limits.

    q: (..., 7) radians; joint_limits: (7, 2) [lower, upper] radians.
    Returns (..., 7) float32, not clipped (callers validate limits).
    """
    q = np.asarray(q, dtype=np.float64)
    lim = np.asarray(joint_limits, dtype=np.float64)
    if q.shape[-1:] != (lim.shape[0],):
        raise EncodingError(f"joint vector has shape {q.shape}, expected (..., {lim.shape[0]})")
    return ((q - lim[:, 0]) / (lim[:, 1] - lim[:, 0])).astype(np.float32)


def unscale_joints(u: np.ndarray, joint_limits: np.ndarray) -> np.ndarray:
    """[0, 1] -> joint angles in radians, clipped to the limits. u: (..., 7)."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    lim = np.asarray(joint_limits, dtype=np.float64)
    return lim[:, 0] + u * (lim[:, 1] - lim[:, 0])


def positional_encoding(rows: int = IMAGE_SIZE, dims: int = IMAGE_SIZE) -> np.ndarray:
    """Sinusoidal positional encoding (Vaswani et al. 2017), mapped to [0, 1].

    Returns (rows, dims) float32; row = position, even columns sin, odd cos.
    """
    pos = np.arange(rows, dtype=np.float64)[:, None]
    i = np.arange(dims, dtype=np.float64)[None, :]
    angle = pos / np.power(10000.0, (2.0 * np.floor(i / 2.0)) / dims)
    pe = np.where(i % 2 == 0, np.sin(angle), np.cos(angle))
    return ((pe + 1.0) * 0.5).astype(np.float32)


_PE: Final = positional_encoding()


def condition_channel(start: np.ndarray, goal: np.ndarray, joint_limits: np.ndarray) -> np.ndarray:
    """The fifth channel: 14 scaled joint values then the positional encoding.

    start, goal: (7,) radians. Returns (32, 32) float32.
    """
    values = np.concatenate([scale_joints(start, joint_limits), scale_joints(goal, joint_limits)])
    _check_finite("start/goal", values)
    channel = _PE.copy().reshape(-1)
    channel[:CONDITION_LENGTH] = np.clip(values, 0.0, 1.0)
    return channel.reshape(IMAGE_SIZE, IMAGE_SIZE)


def read_condition(y0: np.ndarray, joint_limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`condition_channel`: (5, 32, 32) -> (start (7,), goal (7,)) radians."""
    flat = np.asarray(y0)[4].reshape(-1)[:CONDITION_LENGTH]
    return unscale_joints(flat[:N_JOINTS], joint_limits), unscale_joints(flat[N_JOINTS:], joint_limits)


def _area_resize(img: np.ndarray, size: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Area-average resize of (H, W[, C]) to (size, size[, C]) using only ``valid`` pixels.

    Bins are the integer partition of rows/columns, so any H, W >= size works.
    Cells with no valid pixel are 0.
    """
    h, w = img.shape[:2]
    if h < size or w < size:
        raise EncodingError(f"image of {w}x{h} is smaller than {size}x{size}")
    if h % size == 0 and w % size == 0:
        # Whole blocks (640x480, 320x240...): the same means by reshaping, ~10x faster.
        x = img.astype(np.float32)
        if x.ndim == 2:
            x = x[..., None]
        bh, bw = h // size, w // size
        if valid is None:
            return x.reshape(size, bh, size, bw, -1).mean(axis=(1, 3), dtype=np.float64)
        wgt = valid.astype(np.float32)
        num = (x * wgt[..., None]).reshape(size, bh, size, bw, -1).sum(axis=(1, 3), dtype=np.float64)
        den = wgt.reshape(size, bh, size, bw).sum(axis=(1, 3), dtype=np.float64)[..., None]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, num / np.maximum(den, 1e-12), 0.0)
    img = img.astype(np.float64)
    if img.ndim == 2:
        img = img[..., None]
    weight = np.ones((h, w), dtype=np.float64) if valid is None else valid.astype(np.float64)
    rows = np.minimum((np.arange(h) * size) // h, size - 1)
    cols = np.minimum((np.arange(w) * size) // w, size - 1)
    cell = (rows[:, None] * size + cols[None, :]).reshape(-1)
    wflat = weight.reshape(-1)
    total_w = np.bincount(cell, weights=wflat, minlength=size * size)
    out = np.empty((size * size, img.shape[2]))
    for c in range(img.shape[2]):
        out[:, c] = np.bincount(cell, weights=(img[..., c].reshape(-1) * wflat), minlength=size * size)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(total_w[:, None] > 0, out / np.maximum(total_w[:, None], 1e-12), 0.0)
    return out.reshape(size, size, img.shape[2])


def _check_frame(rgb: np.ndarray, depth_m: np.ndarray, depth_range) -> tuple[float, float]:
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise EncodingError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if depth_m.shape != rgb.shape[:2]:
        raise EncodingError(f"depth {depth_m.shape} and rgb {rgb.shape[:2]} differ in size")
    d_min, d_max = float(depth_range[0]), float(depth_range[1])
    if not d_max > d_min:
        raise EncodingError("depth_range must be (min, max) with max > min")
    return d_min, d_max


def _assemble(rgb_small: np.ndarray, depth_small: np.ndarray, has_depth: np.ndarray, start, goal,
              joint_limits, d_min: float, d_max: float) -> np.ndarray:
    depth_norm = np.where(has_depth, np.clip((depth_small - d_min) / (d_max - d_min), 0.0, 1.0), 0.0)
    y0 = np.empty((CHANNELS, IMAGE_SIZE, IMAGE_SIZE), dtype=np.float32)
    y0[0:3] = np.transpose(rgb_small, (2, 0, 1))
    y0[3] = depth_norm
    y0[4] = condition_channel(start, goal, joint_limits)
    return y0


def encode_rgbd(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    joint_limits: np.ndarray,
    depth_range: tuple[float, float],
) -> np.ndarray:
    """Build the RGB-D+ image y0 from a frame as it is (the paper's encoding, no re-projection).

    rgb: (H, W, 3) uint8; depth_m: (H, W) float metres, 0/NaN = no reading;
    start, goal: (7,) radians; joint_limits: (7, 2); depth_range: (min, max) m.
    Returns (5, 32, 32) float32 in [0, 1].
    """
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    d_min, d_max = _check_frame(rgb, depth_m, depth_range)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    depth_clean = np.where(valid, depth_m, 0.0)
    rgb_small = _area_resize(rgb, IMAGE_SIZE) / 255.0
    depth_small = _area_resize(depth_clean, IMAGE_SIZE, valid)[..., 0]
    has_depth = _area_resize(valid.astype(np.float64), IMAGE_SIZE)[..., 0] > 0
    return _assemble(rgb_small, depth_small, has_depth, start, goal, joint_limits, d_min, d_max)


def canonical_view(rgb: np.ndarray, depth_m: np.ndarray, camera: Camera, canonical_camera: Camera,
                   factor: int = REPROJECT_FACTOR) -> tuple[np.ndarray, np.ndarray]:
    """The frame drawn into the canonical camera at (32 * factor)^2: (rgb (S, S, 3) float32 0..255,
    depth (S, S) float32 metres, 0 = hole). See :func:`encode_frame`."""
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    _check_frame(rgb, depth_m, (0.0, 1.0))
    size = IMAGE_SIZE * int(factor)
    try:
        return reproject(rgb, depth_m, camera, canonical_camera, size, size)
    except ReprojectError as exc:
        raise EncodingError(str(exc)) from None


def encode_frame(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    camera: Camera,
    canonical_camera: Camera | None,
    start: np.ndarray,
    goal: np.ndarray,
    joint_limits: np.ndarray,
    depth_range: tuple[float, float],
) -> np.ndarray:
    """THE encoding of a frame for the generator, in training and in the service.

    rgb: (H, W, 3) uint8; depth_m: (H, W) float metres along ``camera``'s
    optical axis, 0/NaN = no reading; camera: the frame's camera (pose in the
    base frame, K for H x W); canonical_camera: the model card's training
    camera (None = no re-projection: :func:`encode_rgbd`, the paper's input);
    start, goal: (7,) radians; joint_limits: (7, 2); depth_range: (min, max) m.
    The frame is re-projected into ``canonical_camera`` (z-buffer at
    ``REPROJECT_FACTOR * 32`` a side), then area-averaged to 32 x 32 over the
    cells a point reached; cells none reached are 0 in RGB and depth.
    Returns (5, 32, 32) float32 in [0, 1]. Raises EncodingError.
    """
    if canonical_camera is None:
        return encode_rgbd(rgb, depth_m, start, goal, joint_limits, depth_range)
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    d_min, d_max = _check_frame(rgb, depth_m, depth_range)
    rgb_c, depth_c = canonical_view(rgb, depth_m, camera, canonical_camera)
    valid = depth_c > 0
    rgb_small = _area_resize(rgb_c, IMAGE_SIZE, valid) / 255.0
    depth_small = _area_resize(depth_c, IMAGE_SIZE, valid)[..., 0]
    has_depth = _area_resize(valid.astype(np.float32), IMAGE_SIZE)[..., 0] > 0
    return _assemble(rgb_small, depth_small, has_depth, start, goal, joint_limits, d_min, d_max)


def beta_hat(t: int | np.ndarray) -> np.ndarray:
    """Cumulative product of (1 - beta) up to step t (DDPM's alpha-bar), t in [1, DIFFUSION_STEPS]."""
    betas = np.linspace(DIFFUSION_BETA_START, DIFFUSION_BETA_END, DIFFUSION_STEPS, dtype=np.float64)
    cum = np.cumprod(1.0 - betas)
    t = np.asarray(t)
    if np.any(t < 1) or np.any(t > DIFFUSION_STEPS):
        raise EncodingError(f"diffusion step must be in [1, {DIFFUSION_STEPS}]")
    return cum[t - 1]


def diffuse(y0: np.ndarray, beta_hat_t: float | np.ndarray, eps: np.ndarray, *,
            clean_condition: bool = False) -> np.ndarray:
    """One forward-diffusion step y_t = sqrt(b) y0 + sqrt(1 - b) eps (Algorithm 1, line 3).

    y0: (..., 5, 32, 32); beta_hat_t: scalar or broadcastable (..., 1, 1, 1); eps like y0.
    clean_condition: keep channel 4 (start, goal, positional encoding) as it is in y0 and
    diffuse the image channels only (not in the paper; a model card says so in its
    hyper-parameters as ``clean_condition``). At the paper's setting the noise on the 14
    condition cells alone moves a straight start-goal line by ~0.24 (mean row distance in
    scaled joint space at t = 25), twice the ground truth's own distance from that line.
    """
    b = np.asarray(beta_hat_t, dtype=np.float32)
    y_t = (np.sqrt(b) * y0 + np.sqrt(1.0 - b) * eps).astype(np.float32)
    if clean_condition:
        y_t[..., 4, :, :] = np.asarray(y0, dtype=np.float32)[..., 4, :, :]
    return y_t


def exemplars_to_matrix(exemplars: np.ndarray, k: int, joint_limits: np.ndarray) -> np.ndarray:
    """Ordered exemplars (n, 7) radians -> fixed (k, 7) matrix in [0, 1].

    Rows are repeated or dropped by nearest index along the path, so every row
    is a real exemplar (interpolating between exemplars could invent states
    inside obstacles).
    """
    ex = np.asarray(exemplars, dtype=np.float64)
    if ex.ndim != 2 or ex.shape[1] != N_JOINTS or ex.shape[0] == 0:
        raise EncodingError(f"exemplars must be (n>=1, 7), got {ex.shape}")
    _check_finite("exemplars", ex)
    idx = np.rint(np.linspace(0, ex.shape[0] - 1, k)).astype(int)
    return np.clip(scale_joints(ex[idx], joint_limits), 0.0, 1.0)


def matrix_to_exemplars(matrix: np.ndarray, joint_limits: np.ndarray) -> np.ndarray:
    """(..., k, 7) matrix in [0, 1] -> exemplars in radians, consecutive duplicates kept."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape[-1] != N_JOINTS:
        raise EncodingError(f"exemplar matrix must end in 7 columns, got {m.shape}")
    return unscale_joints(m, joint_limits)
