"""Wire images -> numpy arrays: base64, PNG/JPEG colour, 16-bit PNG or .npy depth.

Runs in the planning workers (never on the event loop). Every refusal raises
:class:`CodecError` (a ``ValueError``) carrying ``field`` (the request field it
is about, e.g. ``"rgb.data"``) and ``code`` (a stable snake_case reason), which
the HTTP layer turns into a 422 problem+json; :class:`ImageTooLarge` is the
pixel-cap refusal. Nothing here trusts sizes: an image's dimensions are read
from its header and checked against ``max_pixels`` before it is decompressed.

8-bit RGB and 16-bit grey PNGs, the layouts clients send, are decoded by :mod:`service.png` (strict,
2-3x faster); every other file, and any file that path does not accept, goes through Pillow.

Formats:
  rgb    ``png`` / ``jpeg``: 8-bit colour; grey, palette, RGBA, CMYK are converted
         to RGB; 16-bit and float images are refused. -> (H, W, 3) uint8.
  depth  ``png16_mm``: single-channel 16-bit PNG, millimetres (0 = no reading)
         -> (H, W) uint16; ``npy_f32_m``: ``numpy.save`` of a 2-D float32 array,
         metres (NaN or 0 = no reading), no pickles -> (H, W) float32.
"""

from __future__ import annotations

import binascii
import io
import warnings
from concurrent.futures import Executor
from typing import Final

import numpy as np
import pybase64

from . import png
from .overlap import beside

PNG_MAGIC: Final = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC: Final = b"\xff\xd8\xff"
NPY_MAGIC: Final = b"\x93NUMPY"
#: Default pixel cap per image (1920 x 1200).
DEFAULT_MAX_PIXELS: Final = 1920 * 1200

_RGB_MODES_CONVERTIBLE: Final = frozenset({"RGB", "RGBA", "RGBX", "L", "LA", "P", "PA", "1", "CMYK", "YCbCr", "La"})
_DEPTH16_MODES: Final = frozenset({"I;16", "I;16L", "I;16B", "I;16N"})


class CodecError(ValueError):
    """An image in the request cannot be used. ``field``: request field; ``code``: reason."""

    def __init__(self, message: str, field: str, code: str = "bad_image") -> None:
        super().__init__(message)
        self.field = field
        self.code = code

    def __reduce__(self):  # picklable across the worker boundary
        return (type(self), (str(self), self.field, self.code))


class ImageTooLarge(CodecError):
    """An image has more pixels than the service accepts."""

    def __init__(self, message: str, field: str, code: str = "image_too_large") -> None:
        super().__init__(message, field, code)


def sniff(raw: bytes) -> str | None:
    """The container of some image bytes: ``"png"``, ``"jpeg"``, ``"npy"`` or None."""
    if raw.startswith(PNG_MAGIC):
        return "png"
    if raw.startswith(JPEG_MAGIC):
        return "jpeg"
    if raw.startswith(NPY_MAGIC):
        return "npy"
    return None


def rgb_encoding_of(raw: bytes) -> str | None:
    """Wire encoding of an uploaded colour file (by magic bytes): ``png``, ``jpeg`` or None."""
    kind = sniff(raw)
    return kind if kind in ("png", "jpeg") else None


def depth_encoding_of(raw: bytes) -> str | None:
    """Wire encoding of an uploaded depth file (by magic bytes): ``png16_mm``, ``npy_f32_m`` or None."""
    return {"png": "png16_mm", "npy": "npy_f32_m"}.get(sniff(raw) or "")


def b64decode(data: str | bytes, field: str) -> bytes:
    """Standard, padded base64 -> bytes. Raises :class:`CodecError` (``bad_base64``)."""
    if isinstance(data, str):
        try:
            data = data.encode("ascii")
        except UnicodeEncodeError:
            raise CodecError(f"{field} is not valid base64 (non-ASCII characters)", field, "bad_base64") from None
    try:
        # SIMD base64 (4x binascii's strict mode on 1.6 MB); validate=True refuses what strict mode refuses:
        # characters outside the alphabet, misplaced or excess padding, data after the padding
        raw = pybase64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise CodecError(f"{field} is not valid base64: {exc}", field, "bad_base64") from None
    if not raw:
        raise CodecError(f"{field} is empty", field, "bad_base64")
    return raw


def _check_pixels(w: int, h: int, max_pixels: int, field: str) -> None:
    if w <= 0 or h <= 0:
        raise CodecError(f"{field}: image has no pixels ({w}x{h})", field)
    if w * h > max_pixels:
        raise ImageTooLarge(f"{field}: image is {w}x{h} = {w * h} pixels, above the limit of {max_pixels}", field)


def _open_image(raw: bytes, fmt: str, field: str, max_pixels: int):
    """PIL image of ``raw`` (format ``fmt``: PNG or JPEG), size checked, pixels loaded."""
    from PIL import Image, UnidentifiedImageError

    kind = sniff(raw)
    want = fmt.lower()
    if kind != want:
        what = {"png": "a PNG", "jpeg": "a JPEG", "npy": "a .npy array"}.get(kind or "", "no known image format")
        raise CodecError(f"{field} is not a {fmt} image (its bytes are {what})", field, "bad_image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(raw), formats=[fmt])
            _check_pixels(img.width, img.height, max_pixels, field)
            img.load()
    except CodecError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise ImageTooLarge(f"{field}: image is too large to decode", field) from None
    except UnidentifiedImageError:  # its message names a Python object, not the problem
        raise CodecError(f"{field} is a corrupt or truncated {fmt}: its header cannot be read", field,
                         "bad_image") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise CodecError(f"{field} is a corrupt or truncated {fmt}: {exc}", field, "bad_image") from None
    return img


def decode_rgb(raw: bytes, encoding: str, max_pixels: int = DEFAULT_MAX_PIXELS, field: str = "rgb") -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB. ``encoding``: ``png`` | ``jpeg``."""
    if encoding not in ("png", "jpeg"):
        raise CodecError(f"{field}.encoding must be 'png' or 'jpeg', not {encoding!r}", f"{field}.encoding", "bad_encoding")
    if encoding == "png":
        arr = png.decode(raw, max_pixels)  # the common layout, strictly checked; anything else goes to Pillow
        if arr is not None and arr.ndim == 3:
            return arr
    img = _open_image(raw, "PNG" if encoding == "png" else "JPEG", f"{field}.data", max_pixels)
    if img.mode not in _RGB_MODES_CONVERTIBLE:
        raise CodecError(
            f"{field}: a {img.mode} image is not an 8-bit colour image (send 8-bit RGB, RGBA or grey)",
            f"{field}.data",
            "bad_image_mode",
        )
    if img.mode != "RGB":
        img = img.convert("RGB")
    arr = np.asarray(img, dtype=np.uint8)
    if arr.ndim != 3 or arr.shape[2] != 3:  # pragma: no cover - PIL guarantees this for RGB
        raise CodecError(f"{field}: decoded to shape {arr.shape}, expected (H, W, 3)", f"{field}.data", "bad_image_mode")
    return np.ascontiguousarray(arr)


def _decode_png16(raw: bytes, field: str, max_pixels: int) -> np.ndarray:
    arr = png.decode(raw, max_pixels)
    if arr is not None and arr.ndim == 2:
        return arr
    img = _open_image(raw, "PNG", field, max_pixels)
    if img.mode not in _DEPTH16_MODES:
        hint = " (8-bit PNGs cannot hold millimetres; send 16-bit)" if img.mode in ("L", "P", "1") else ""
        raise CodecError(
            f"{field}: png16_mm depth must be a single-channel 16-bit PNG, got mode {img.mode}{hint}",
            field,
            "bad_depth_format",
        )
    arr = np.asarray(img)
    if arr.dtype != np.uint16:
        arr = arr.astype(np.uint16)
    return np.ascontiguousarray(arr)


def _decode_npy(raw: bytes, field: str, max_pixels: int) -> np.ndarray:
    if sniff(raw) != "npy":
        what = {"png": "a PNG", "jpeg": "a JPEG"}.get(sniff(raw) or "", "not a .npy file")
        raise CodecError(f"{field}: npy_f32_m depth must be numpy.save bytes, got {what}", field, "bad_depth_format")
    buf = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    except (ValueError, OSError, SyntaxError, EOFError) as exc:
        raise CodecError(f"{field}: malformed .npy header: {exc}", field, "bad_depth_format") from None
    if dtype.hasobject:
        raise CodecError(f"{field}: .npy with Python objects is refused", field, "bad_depth_format")
    if len(shape) != 2:
        raise CodecError(f"{field}: npy_f32_m depth must be 2-D (H, W), got shape {tuple(shape)}", field, "bad_depth_format")
    if dtype.kind != "f" or dtype.itemsize != 4:
        raise CodecError(f"{field}: npy_f32_m depth must be float32 metres, got {dtype}", field, "bad_depth_format")
    _check_pixels(int(shape[1]), int(shape[0]), max_pixels, field)
    buf.seek(0)
    try:
        arr = np.load(buf, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise CodecError(f"{field}: corrupt or truncated .npy: {exc}", field, "bad_depth_format") from None
    return np.ascontiguousarray(arr, dtype=np.float32)


def decode_depth(raw: bytes, encoding: str, max_pixels: int = DEFAULT_MAX_PIXELS, field: str = "depth") -> np.ndarray:
    """Depth bytes -> (H, W) uint16 mm (``png16_mm``) or float32 m (``npy_f32_m``)."""
    if encoding == "png16_mm":
        return _decode_png16(raw, f"{field}.data", max_pixels)
    if encoding == "npy_f32_m":
        return _decode_npy(raw, f"{field}.data", max_pixels)
    raise CodecError(
        f"{field}.encoding must be 'png16_mm' or 'npy_f32_m', not {encoding!r}", f"{field}.encoding", "bad_encoding"
    )


def decode_frame(
    rgb: bytes | str,
    rgb_encoding: str,
    depth: bytes | str,
    depth_encoding: str,
    *,
    camera_size: tuple[int, int] | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    pool: Executor | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One RGB-D frame from the wire.

    rgb, depth: raw file bytes, or a base64 ``str`` (the JSON form).
    camera_size: (width, height) the camera says, checked when given.
    pool: an executor that decodes the colour image while this thread decodes a PNG depth (inflate and the
    row filters release the GIL; a .npy depth takes ~0.5 ms, less than handing the colour image over costs);
    the same images and the same first error (the colour image's) either way.
    Returns rgb (H, W, 3) uint8 and depth (H, W) uint16 mm or float32 m.
    """
    rgb_raw = b64decode(rgb, "rgb.data") if isinstance(rgb, str) else bytes(rgb)
    depth_raw = b64decode(depth, "depth.data") if isinstance(depth, str) else bytes(depth)
    decoding = beside(pool if depth_encoding == "png16_mm" else None, decode_rgb, rgb_raw, rgb_encoding, max_pixels)
    try:
        depth_img = decode_depth(depth_raw, depth_encoding, max_pixels)
    except Exception:
        decoding.result()  # a bad colour image is the error to report, as when it is decoded first
        raise
    rgb_img = decoding.result()
    (h, w), (dh, dw) = rgb_img.shape[:2], depth_img.shape
    if (dh, dw) != (h, w):
        raise CodecError(
            f"depth is {dw}x{dh} but rgb is {w}x{h}: both images must have the same size", "depth.data", "size_mismatch"
        )
    if camera_size is not None and (w, h) != tuple(camera_size):
        cw, ch = camera_size
        raise CodecError(
            f"images are {w}x{h} but camera.width x camera.height is {cw}x{ch}", "camera", "size_mismatch"
        )
    return rgb_img, depth_img
