"""service.png: the fast PNG path decodes what Pillow decodes, byte for byte, and answers None (Pillow's turn)
for every file it does not fully check. PNGs are built here by hand so that each of the five row filters
(and the first row's special cases) is exercised, which Pillow's own encoder does not choose on demand."""

from __future__ import annotations

import io
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service import codec, png


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _filter_rows(img: np.ndarray, bpp: int, filters: list[int]) -> bytes:
    """PNG-filter each row of img (H, S) uint8 with filters[r % len(filters)]."""
    h, s = img.shape
    out = bytearray()
    prev = np.zeros(s, np.int32)
    for r in range(h):
        f = filters[r % len(filters)]
        x = img[r].astype(np.int32)
        a = np.concatenate([np.zeros(bpp, np.int32), x[:-bpp]])
        c = np.concatenate([np.zeros(bpp, np.int32), prev[:-bpp]])
        b = prev
        if f == 0:
            pred = np.zeros(s, np.int32)
        elif f == 1:
            pred = a
        elif f == 2:
            pred = b
        elif f == 3:
            pred = (a + b) >> 1
        else:
            p = a + b - c
            pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
            pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        out.append(f)
        out += ((x - pred) & 0xFF).astype(np.uint8).tobytes()
        prev = x
    return bytes(out)


def _png_file(img: np.ndarray, depth: int, colour: int, filters: list[int], extra: bytes = b"") -> bytes:
    h, w = img.shape[:2]
    if depth == 16:
        rows = img.astype(">u2").view(np.uint8).reshape(h, -1)
        bpp = 2
    else:
        rows = img.reshape(h, -1)
        bpp = 3
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    data = zlib.compress(_filter_rows(rows, bpp, filters))
    return (png._SIGNATURE + _chunk(b"IHDR", ihdr) + extra + _chunk(b"IDAT", data[:len(data) // 2])
            + _chunk(b"IDAT", data[len(data) // 2:]) + _chunk(b"IEND", b""))


def _pillow(raw: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(raw)))


@pytest.mark.parametrize("first", [0, 1, 2, 3, 4])
def test_every_filter_matches_pillow(first):
    rng = np.random.default_rng(first)
    rgb = rng.integers(0, 256, (9, 13, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (9, 13), dtype=np.uint16)
    order = [first] + [f for f in range(5) if f != first]  # the first row gets each filter once
    for img, bits, colour in ((rgb, 8, 2), (depth, 16, 0)):
        raw = _png_file(img, bits, colour, order)
        got = png.decode(raw, 10_000)
        assert got is not None and got.dtype == img.dtype
        np.testing.assert_array_equal(got, img)
        np.testing.assert_array_equal(got, _pillow(raw))


def test_pillow_written_files_and_the_codec_route():
    rng = np.random.default_rng(7)
    rgb = (rng.random((48, 64, 3)) * 40 + np.linspace(0, 200, 64)[None, :, None]).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    np.testing.assert_array_equal(png.decode(buf.getvalue(), 10_000), rgb)
    np.testing.assert_array_equal(codec.decode_rgb(buf.getvalue(), "png"), rgb)
    depth = rng.integers(300, 4000, (48, 64)).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(depth).save(buf, format="PNG")
    np.testing.assert_array_equal(codec.decode_depth(buf.getvalue(), "png16_mm"), depth)


def _flip(raw: bytes, at: int) -> bytes:
    b = bytearray(raw)
    b[at] ^= 0x01
    return bytes(b)


def test_anything_not_fully_checked_is_left_to_pillow():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    good = _png_file(img, 8, 2, [4])
    idat_at = good.index(b"IDAT") + 6
    cases = {
        "truncated": good[:-6],
        "no IEND": good[: good.index(b"IEND") - 4],
        "IDAT CRC": _flip(good, idat_at),
        "transparency": _png_file(img, 8, 2, [0], extra=_chunk(b"tRNS", b"\x00\x01\x00\x02\x00\x03")),
        "palette chunk": _png_file(img, 8, 2, [0], extra=_chunk(b"PLTE", bytes(range(9)))),
        "second IHDR": _png_file(img, 8, 2, [0], extra=_chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))),
        "over the pixel cap": good,
    }
    for name, raw in cases.items():
        assert png.decode(raw, 63 if name == "over the pixel cap" else 10_000) is None, name
    # a bad filter byte, and a stream one byte short, with CRCs intact
    rows = bytearray(_filter_rows(img.reshape(8, -1), 3, [0]))
    rows[0] = 5
    ihdr = _chunk(b"IHDR", struct.pack(">IIBBBBB", 8, 8, 8, 2, 0, 0, 0))
    for payload in (bytes(rows), _filter_rows(img.reshape(8, -1), 3, [0])[:-1]):
        raw = png._SIGNATURE + ihdr + _chunk(b"IDAT", zlib.compress(payload)) + _chunk(b"IEND", b"")
        assert png.decode(raw, 10_000) is None
    # layouts this path does not decode: grey 8-bit, RGBA, 16-bit RGB, interlaced
    for arr, mode in ((img[..., 0], "L"), (np.dstack([img, img[..., :1]]), "RGBA")):
        buf = io.BytesIO()
        Image.fromarray(arr, mode).save(buf, format="PNG")
        assert png.decode(buf.getvalue(), 10_000) is None
    long_ihdr = good.replace(good[8:33], _chunk(b"IHDR", struct.pack(">IIBBBBB", 8, 8, 8, 2, 0, 0, 0) + b"\x00"))
    assert png.header(long_ihdr) is None and png.decode(long_ihdr, 10_000) is None  # IHDR is 13 bytes
    interlaced = good.replace(good[8:33], _chunk(b"IHDR", struct.pack(">IIBBBBB", 8, 8, 8, 2, 0, 0, 1)))
    assert png.header(interlaced)[4] == 1 and png.decode(interlaced, 10_000) is None


def test_the_codec_still_explains_what_the_fast_path_refuses():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    good = _png_file(img, 8, 2, [1])
    with pytest.raises(codec.CodecError) as exc:
        codec.decode_rgb(good[:40], "png")
    assert exc.value.field == "rgb.data"
    with pytest.raises(codec.ImageTooLarge):
        codec.decode_rgb(good, "png", max_pixels=63)
    # a 16-bit grey PNG is a depth image, not colour; an RGB PNG is not depth
    depth = _png_file(rng.integers(0, 65536, (8, 8), dtype=np.uint16), 16, 0, [2])
    with pytest.raises(codec.CodecError):
        codec.decode_rgb(depth, "png")
    with pytest.raises(codec.CodecError) as exc:
        codec.decode_depth(good, "png16_mm")
    assert exc.value.code == "bad_depth_format"


def test_warm_up_compiles_what_decode_runs():
    # decode's rows are a read-only view of the inflated bytes; numba compiles that type apart, so a warm-up on
    # a writable array would leave the first request to compile (seconds with an empty cache). A fresh process:
    # this one may have decoded already.
    code = ("from service import png; png.warm_up(); "
            "print(sorted(s[0].mutable for s in png._unfilter.signatures))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    assert out == "[False]"
