"""service.codec: wire images -> arrays, and every refusal is a CodecError with a field."""

from __future__ import annotations

import base64
import io
import pickle

import numpy as np
import pytest
from PIL import Image

from service.codec import (
    CodecError,
    ImageTooLarge,
    b64decode,
    decode_depth,
    decode_frame,
    decode_rgb,
    depth_encoding_of,
    rgb_encoding_of,
)


def _png(arr: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(arr) if mode is None else Image.fromarray(arr).convert(mode)
    img.save(buf, format="PNG")
    return buf.getvalue()


def _jpeg(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 255, (12, 16, 3), dtype=np.uint8)
DEPTH_MM = RNG.integers(0, 5000, (12, 16)).astype(np.uint16)
DEPTH_M = (DEPTH_MM / 1000.0).astype(np.float32)


def test_rgb_png_round_trip_and_conversions():
    assert np.array_equal(decode_rgb(_png(RGB), "png"), RGB)
    rgba = np.concatenate([RGB, np.full((12, 16, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(decode_rgb(_png(rgba), "png"), RGB)
    grey = decode_rgb(_png(RGB[..., 0]), "png")
    assert grey.shape == (12, 16, 3) and grey.dtype == np.uint8
    assert np.array_equal(grey[..., 1], RGB[..., 0])
    pal = decode_rgb(_png(RGB, mode="P"), "png")
    assert pal.shape == (12, 16, 3)
    jpg = decode_rgb(_jpeg(RGB), "jpeg")
    assert jpg.shape == (12, 16, 3) and jpg.dtype == np.uint8


def test_depth_png16_and_npy_round_trip():
    out = decode_depth(_png(DEPTH_MM), "png16_mm")
    assert out.dtype == np.uint16 and np.array_equal(out, DEPTH_MM)
    out = decode_depth(_npy(DEPTH_M), "npy_f32_m")
    assert out.dtype == np.float32 and np.array_equal(out, DEPTH_M)
    big_endian = decode_depth(_npy(DEPTH_M.astype(">f4")), "npy_f32_m")
    assert big_endian.dtype == np.float32 and np.array_equal(big_endian, DEPTH_M)
    nan = DEPTH_M.copy()
    nan[0, 0] = np.nan
    assert np.isnan(decode_depth(_npy(nan), "npy_f32_m")[0, 0])


def test_sniffing_uploads():
    assert rgb_encoding_of(_png(RGB)) == "png"
    assert rgb_encoding_of(_jpeg(RGB)) == "jpeg"
    assert rgb_encoding_of(b"GIF89a....") is None
    assert depth_encoding_of(_png(DEPTH_MM)) == "png16_mm"
    assert depth_encoding_of(_npy(DEPTH_M)) == "npy_f32_m"
    assert depth_encoding_of(b"hello") is None


@pytest.mark.parametrize(
    "data, code",
    [("!!!!", "bad_base64"), ("QUJ", "bad_base64"), ("", "bad_base64"), ("é", "bad_base64"),
     ("QU\nJD", "bad_base64"), ("QUJD QUJD", "bad_base64"), ("=QUJD", "bad_base64"), ("QQ==QUJD", "bad_base64"),
     ("QU=J", "bad_base64"), ("QUJD-_", "bad_base64")],
)
def test_bad_base64(data, code):
    with pytest.raises(CodecError) as info:
        b64decode(data, "rgb.data")
    assert info.value.code == code and info.value.field == "rgb.data"


@pytest.mark.parametrize(
    "raw, encoding, code",
    [
        pytest.param(b"not a png", "png", "bad_image", id="not-a-png"),
        pytest.param(_png(RGB)[:60], "png", "bad_image", id="truncated-png"),
        pytest.param(_jpeg(RGB), "png", "bad_image", id="jpeg-declared-png"),
        pytest.param(_png(RGB), "jpeg", "bad_image", id="png-declared-jpeg"),
        pytest.param(_png(DEPTH_MM), "png", "bad_image_mode", id="16-bit-as-rgb"),
        pytest.param(_png(RGB), "png16_mm", "bad_encoding", id="depth-encoding-for-rgb"),
    ],
)
def test_rgb_refusals(raw, encoding, code):
    with pytest.raises(CodecError) as info:
        decode_rgb(raw, encoding)
    assert info.value.code == code
    assert info.value.field.startswith("rgb")


@pytest.mark.parametrize(
    "raw, encoding, code",
    [
        pytest.param(_png(DEPTH_MM.astype(np.uint8)), "png16_mm", "bad_depth_format", id="8-bit-png"),
        pytest.param(_png(RGB), "png16_mm", "bad_depth_format", id="rgb-png"),
        pytest.param(b"\x89PNG\r\n\x1a\n garbage", "png16_mm", "bad_image", id="corrupt-png"),
        pytest.param(_npy(DEPTH_M.astype(np.float64)), "npy_f32_m", "bad_depth_format", id="float64"),
        pytest.param(_npy(DEPTH_MM), "npy_f32_m", "bad_depth_format", id="uint16-npy"),
        pytest.param(_npy(np.zeros((2, 3, 4), np.float32)), "npy_f32_m", "bad_depth_format", id="3-d"),
        pytest.param(_npy(DEPTH_M)[:-10], "npy_f32_m", "bad_depth_format", id="truncated-npy"),
        pytest.param(b"\x93NUMPY junk", "npy_f32_m", "bad_depth_format", id="junk-npy"),
        pytest.param(_png(DEPTH_MM), "npy_f32_m", "bad_depth_format", id="png-declared-npy"),
        pytest.param(_npy(DEPTH_M), "png", "bad_encoding", id="rgb-encoding-for-depth"),
    ],
)
def test_depth_refusals(raw, encoding, code):
    with pytest.raises(CodecError) as info:
        decode_depth(raw, encoding)
    assert info.value.code == code
    assert info.value.field.startswith("depth")


def test_object_npy_refused_without_unpickling():
    buf = io.BytesIO()
    np.save(buf, np.array([[object()]], dtype=object), allow_pickle=True)
    with pytest.raises(CodecError) as info:
        decode_depth(buf.getvalue(), "npy_f32_m")
    assert info.value.code == "bad_depth_format"


def test_pixel_cap_checked_from_header():
    with pytest.raises(ImageTooLarge):
        decode_rgb(_png(RGB), "png", max_pixels=100)
    with pytest.raises(ImageTooLarge):
        decode_depth(_npy(DEPTH_M), "npy_f32_m", max_pixels=100)
    with pytest.raises(ImageTooLarge) as info:
        decode_depth(_png(DEPTH_MM), "png16_mm", max_pixels=100)
    assert info.value.code == "image_too_large"


def test_decode_frame_sizes_and_base64():
    b64 = lambda raw: base64.b64encode(raw).decode()  # noqa: E731
    rgb, depth = decode_frame(b64(_png(RGB)), "png", _npy(DEPTH_M), "npy_f32_m", camera_size=(16, 12))
    assert rgb.shape == (12, 16, 3) and depth.shape == (12, 16)
    with pytest.raises(CodecError) as info:
        decode_frame(_png(RGB), "png", _npy(DEPTH_M[:6, :8]), "npy_f32_m")
    assert info.value.code == "size_mismatch" and info.value.field == "depth.data"
    with pytest.raises(CodecError) as info:
        decode_frame(_png(RGB), "png", _npy(DEPTH_M), "npy_f32_m", camera_size=(640, 480))
    assert info.value.code == "size_mismatch" and info.value.field == "camera"


def test_decode_frame_on_a_pool_gives_the_same_images_and_the_first_error():
    """With a pool the colour image decodes on its thread beside the depth: the same arrays, and the error a
    caller sees is the one decoding them in turn gives (the colour image's when both are bad)."""
    from concurrent.futures import ThreadPoolExecutor

    big = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    big_depth = np.random.default_rng(2).integers(0, 5000, (480, 640)).astype(np.uint16)
    bad_rgb, bad_depth = b"\x89PNG\r\n\x1a\n not a colour image", b"\x89PNG\r\n\x1a\n broken"
    with ThreadPoolExecutor(1) as pool:
        for rgb_raw, enc, depth_raw, depth_enc in ((_png(big), "png", _png(big_depth), "png16_mm"),
                                                   (_jpeg(RGB), "jpeg", _npy(DEPTH_M), "npy_f32_m")):
            alone = decode_frame(rgb_raw, enc, depth_raw, depth_enc)
            beside = decode_frame(rgb_raw, enc, depth_raw, depth_enc, pool=pool)
            for a, b in zip(alone, beside):
                assert a.dtype == b.dtype
                np.testing.assert_array_equal(a, b)
        for rgb_raw, depth_raw, field in ((bad_rgb, bad_depth, "rgb.data"), (bad_rgb, _png(DEPTH_MM), "rgb.data"),
                                          (_png(RGB), bad_depth, "depth.data")):
            errors = []
            for executor in (None, pool):
                with pytest.raises(CodecError) as info:
                    decode_frame(rgb_raw, "png", depth_raw, "png16_mm", pool=executor)
                errors.append((info.value.field, info.value.code, str(info.value)))
            assert errors[0] == errors[1] and errors[0][0] == field
        with pytest.raises(CodecError) as info:  # a bad encoding name: the colour image's, before its bytes
            decode_frame(_png(RGB), "gif", bad_depth, "png16_mm", pool=pool)
        assert info.value.code == "bad_encoding"


def test_codec_error_pickles():
    err = pickle.loads(pickle.dumps(ImageTooLarge("too big", "rgb.data")))
    assert isinstance(err, ImageTooLarge) and err.field == "rgb.data" and err.code == "image_too_large"
    assert str(err) == "too big"
