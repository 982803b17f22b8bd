"""Slow and hostile clients against a real server: each gets a 4xx problem+json fast, nothing it sent
is echoed beyond a short excerpt, the server's memory stays bounded, and the next good request works.

One server for the module: 1 worker, no queue (capacity 1, so a stalled upload holding a planning
slot would show as a 503), body deadline 2 s.
"""

from __future__ import annotations

import base64
import io
import json
import socket
import struct
import threading
import time
import zlib
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from .conftest import make_body, empty_frame, npy_b64
from .test_api_http import assert_problem

BODY_TIMEOUT = 2.0
NAMES = ["right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"]
MAX_ANSWER = 2500  # bytes: a problem body with its detail and a few field errors


@pytest.fixture(scope="module")
def hostile(server_factory):
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_QUEUE_SIZE="0",
                        GANPLAN_BODY_TIMEOUT=str(BODY_TIMEOUT)) as server:
        yield server


@pytest.fixture(scope="module")
def http(hostile):
    with httpx.Client(base_url=hostile.url, timeout=60) as client:
        yield client


def vm_hwm_mib(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def assert_short_echo(resp: httpx.Response, hostile_text: str) -> None:
    """The answer is small, and holds no run of more than 200 characters of what was sent."""
    assert len(resp.content) < MAX_ANSWER, len(resp.content)
    run = hostile_text[:201]
    assert run not in resp.text, "more than 200 characters of the input were echoed"


def good_plan_works(http) -> None:
    resp = http.post("/v1/plan", json=make_body(*empty_frame(), allowed_planning_time=0.3))
    assert resp.status_code == 200, resp.text[:300]
    assert resp.json()["error_code"]["name"]


def _connect(url: str) -> socket.socket:
    parts = urlsplit(url)
    return socket.create_connection((parts.hostname, parts.port), timeout=30)


def _read_answer(sock: socket.socket) -> tuple[int, dict, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
    length = int(headers.get("content-length", "0"))
    while len(rest) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        rest += chunk
    return status, headers, rest[:length]


def _headers(path: str, length: int | None, ctype: str = "application/json") -> bytes:
    h = f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\n"
    h += f"Content-Length: {length}\r\n" if length is not None else "Transfer-Encoding: chunked\r\n"
    return (h + "\r\n").encode()


# --------------------------------------------------------------------------- slow bodies


def test_slowloris_gets_408_and_never_holds_a_planning_slot(hostile, http):
    socks = []
    for _ in range(4):  # more stalled uploads than the service has slots (capacity 1)
        s = _connect(hostile.url)
        s.sendall(_headers("/v1/plan", 50_000) + b'{"start_state": ')
        socks.append(s)
    time.sleep(0.3)
    t0 = time.perf_counter()
    good_plan_works(http)  # while 4 bodies are stalled: the slot is free (a 503 here = slot held)
    assert time.perf_counter() - t0 < BODY_TIMEOUT, "the good request waited for the stalled uploads"
    for s in socks:
        t_wait = time.perf_counter()
        status, headers, body = _read_answer(s)
        assert status == 408, body[:300]
        assert headers["content-type"].startswith("application/problem+json")
        assert headers.get("connection") == "close"
        problem = json.loads(body)
        assert problem["code"] == "body_timeout" and problem["request_id"]
        assert time.perf_counter() - t_wait < BODY_TIMEOUT + 1.0
        assert s.recv(1) == b""  # the server closed the connection
        s.close()
    good_plan_works(http)


def test_100mb_body_sent_slowly_413_at_once(hostile, http):
    before = vm_hwm_mib(hostile.pid)
    s = _connect(hostile.url)
    t0 = time.perf_counter()
    s.sendall(_headers("/v1/plan", 100 * 1024 * 1024) + b'{"rgb": {"data": "' + b"A" * 65536)
    status, headers, body = _read_answer(s)
    seconds = time.perf_counter() - t0
    s.close()
    assert status == 413 and json.loads(body)["code"] == "body_too_large"
    assert headers.get("connection") == "close"
    assert seconds < 1.0, seconds
    assert vm_hwm_mib(hostile.pid) - before < 50
    good_plan_works(http)


def test_chunked_body_trickled_past_the_cap_is_cut_off(hostile, http):
    """No Content-Length, 1 MiB chunks every 50 ms: refused (413 past the 20 MiB cap, or 408 at the
    body deadline, whichever comes first), never buffered past the cap."""
    s = _connect(hostile.url)
    t0 = time.perf_counter()
    s.sendall(_headers("/v1/plan", None))
    chunk = b"A" * (1024 * 1024)
    status = None

    def reader(out: list) -> None:
        out.append(_read_answer(s))

    got: list = []
    thread = threading.Thread(target=reader, args=(got,), daemon=True)
    thread.start()
    try:
        for _ in range(100):
            if got:
                break
            s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
            time.sleep(0.05)
    except OSError:
        pass  # the server closed the connection under us: the answer is already there
    thread.join(timeout=BODY_TIMEOUT + 2)
    s.close()
    assert got, "no answer"
    status, _, body = got[0]
    assert status in (408, 413), body[:300]
    assert json.loads(body)["code"] in ("body_timeout", "body_too_large")
    assert time.perf_counter() - t0 < BODY_TIMEOUT + 2
    good_plan_works(http)


# ------------------------------------------------------------------------ decompression bombs


def _png(width: int, height: int, bit_depth: int, color_type: int, row_bytes: int) -> bytes:
    """A real PNG of all-zero rows, compressed as it is streamed (a few hundred kB for gigapixels)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\0" * (1 + row_bytes)
    idat = b"".join(comp.compress(row * 256) for _ in range(height // 256)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


@pytest.fixture(scope="module")
def bombs() -> dict:
    rgb_bomb = _png(40_000, 40_000, 1, 0, 5000)  # 1.6 gigapixels, 1-bit grey: ~0.2 MB
    npy = io.BytesIO()
    np.save(npy, np.zeros((2, 2), np.float32))
    header = npy.getvalue().replace(b"(2, 2)", b"(99999, 99999)")  # header says 10 gigapixels
    return {"rgb": base64.b64encode(rgb_bomb).decode(), "npy": base64.b64encode(header).decode(),
            "rgb_bytes": len(rgb_bomb)}


def test_decompression_bombs_refused_by_header_dimensions(hostile, http, bombs):
    assert bombs["rgb_bytes"] < 2_000_000
    before = vm_hwm_mib(hostile.pid)
    body = make_body(*empty_frame())
    for field, image in (("rgb", {"encoding": "png", "data": bombs["rgb"]}),
                         ("depth", {"encoding": "npy_f32_m", "data": bombs["npy"]})):
        t0 = time.perf_counter()
        resp = http.post("/v1/plan", json={**body, field: image})
        problem = assert_problem(resp, 422, "image_too_large")
        assert time.perf_counter() - t0 < 2.0
        assert problem["errors"][0]["loc"][:2] == ["body", field]
        assert_short_echo(resp, image["data"])
    assert vm_hwm_mib(hostile.pid) - before < 50  # the HTTP process; the worker refused before decoding
    good_plan_works(http)


# ------------------------------------------------------------------------------- JSON


def test_deep_json_400(hostile, http):
    for raw in (b"[" * 200_000, b'{"a":' * 100_000, b'{"start_state": ' + b"[" * 50_000):
        t0 = time.perf_counter()
        resp = http.post("/v1/plan", content=raw, headers={"content-type": "application/json"})
        assert_problem(resp, 400, "bad_json")
        assert time.perf_counter() - t0 < 1.0
        assert_short_echo(resp, raw.decode())
    good_plan_works(http)


def _text(body: dict, old: str, new: str) -> str:
    text = json.dumps(body)
    assert old in text
    return text.replace(old, new, 1)


CAMERA = {"width": 640, "height": 480, "k": [600.0, 0, 320, 0, 600.0, 240, 0, 0, 1],
          "pose": {"position": [1.5, 0, 0.6], "orientation": [0, 0, 0, 1]}}


def _camera(**change) -> dict:
    cam = json.loads(json.dumps(CAMERA))
    for key, value in change.items():
        if key in ("position", "orientation"):
            cam["pose"][key] = value
        elif key.startswith("k"):
            cam["k"][int(key[1:])] = value
        else:
            cam[key] = value
    return cam


_BAD_NUMBERS = [
    ("budget-nan", ('"allowed_planning_time": 5.0', '"allowed_planning_time": NaN')),
    ("budget-inf", ('"allowed_planning_time": 5.0', '"allowed_planning_time": Infinity')),
    ("budget-huge", ('"allowed_planning_time": 5.0', '"allowed_planning_time": 1e308')),
    ("budget-overflow", ('"allowed_planning_time": 5.0', '"allowed_planning_time": 1e999')),
    ("budget-negative", ('"allowed_planning_time": 5.0', '"allowed_planning_time": -0.5')),
    ("budget-zero", ('"allowed_planning_time": 5.0', '"allowed_planning_time": 0')),
    ("budget-string", ('"allowed_planning_time": 5.0', '"allowed_planning_time": "' + "9" * 5000 + '"')),
    ("velocity-scale-zero", ('"seed": 1', '"seed": 1, "max_velocity_scaling_factor": 0')),
    ("velocity-scale-nan", ('"seed": 1', '"seed": 1, "max_velocity_scaling_factor": NaN')),
    ("acceleration-scale-above-1", ('"seed": 1', '"seed": 1, "max_acceleration_scaling_factor": 1.5')),
    ("seed-huge", ('"seed": 1', '"seed": ' + "9" * 4000)),
    ("joint-huge", ('"position": [0.0,', '"position": [1e308,')),
]


@pytest.mark.parametrize("old, new", [c[1] for c in _BAD_NUMBERS], ids=[c[0] for c in _BAD_NUMBERS])
def test_nan_huge_negative_numbers_422(http, plan_body, old, new):
    t0 = time.perf_counter()
    resp = http.post("/v1/plan", content=_text(plan_body, old, new), headers={"content-type": "application/json"})
    code = "joint_out_of_limits" if "1e308," in new else "validation_error"
    assert_problem(resp, 422, code)
    assert time.perf_counter() - t0 < 1.0
    assert_short_echo(resp, new)


_BAD_CAMERAS = [
    ("fx-negative", _camera(k0=-600.0), "validation_error"),
    ("fy-zero", _camera(k4=0.0), "validation_error"),
    ("fx-huge", _camera(k0=1e300), "validation_error"),
    ("cx-huge", _camera(k2=-1e12), "validation_error"),
    ("k-not-pinhole", _camera(k8=2.0), "validation_error"),
    ("position-far", _camera(position=[1e9, 0, 0]), "validation_error"),
    ("quaternion-zero", _camera(orientation=[0, 0, 0, 0]), "validation_error"),
    ("quaternion-not-unit", _camera(orientation=[0, 0, 0.5, 0.5]), "validation_error"),
    ("quaternion-huge", _camera(orientation=[1e200, 0, 0, 0]), "validation_error"),
    ("size-zero", _camera(width=0), "validation_error"),
    ("size-huge", _camera(width=16384, height=16384), "validation_error"),
    ("size-not-frame", _camera(width=320, height=240), "size_mismatch"),
]


@pytest.mark.parametrize("camera, code", [c[1:] for c in _BAD_CAMERAS], ids=[c[0] for c in _BAD_CAMERAS])
def test_bad_intrinsics_and_quaternions_422(http, plan_body, camera, code):
    t0 = time.perf_counter()
    resp = http.post("/v1/plan", json={**plan_body, "camera": camera})
    problem = assert_problem(resp, 422, code)
    assert time.perf_counter() - t0 < 1.0
    assert any(e["loc"][:2] == ["body", "camera"] for e in problem.get("errors") or [{"loc": ["body", "camera"]}])
    assert len(resp.content) < MAX_ANSWER


def _named(plan_body: dict, names: list[str], positions: list[float] | None = None) -> dict:
    pos = positions if positions is not None else list(plan_body["start_state"]["position"])
    return {**plan_body, "start_state": {"name": names, "position": pos}}


_BAD_NAMES = [
    ("duplicate", [NAMES[0], *NAMES[:6]], "validation_error"),
    ("one-megabyte-name", ["x" * 1_000_000, *NAMES[1:]], "validation_error"),
    ("homoglyph", ["rіght_s0", *NAMES[1:]], "invalid_robot_state"),  # Cyrillic i
    ("combining-accent", ["right_s0\u0301", *NAMES[1:]], "invalid_robot_state"),
    ("fullwidth", ["ｒｉｇｈｔ_s0", *NAMES[1:]], "invalid_robot_state"),
    ("nul-and-control", ["right_s0\u0000\u001b[2J", *NAMES[1:]], "invalid_robot_state"),
    ("right-to-left", ["\u202eright_s0", *NAMES[1:]], "invalid_robot_state"),
    ("emoji", ["🤖" * 64, *NAMES[1:]], "invalid_robot_state"),
    ("empty", ["", *NAMES[1:]], "validation_error"),
    ("sixty-five-names", [f"j{i}" for i in range(65)], "validation_error"),
]


@pytest.mark.parametrize("names, code", [c[1:] for c in _BAD_NAMES], ids=[c[0] for c in _BAD_NAMES])
def test_duplicate_and_unicode_joint_names_422(http, plan_body, names, code):
    positions = None if len(names) == 7 else [0.0] * len(names)
    t0 = time.perf_counter()
    resp = http.post("/v1/plan", json=_named(plan_body, names, positions))
    assert_problem(resp, 422, code)
    assert time.perf_counter() - t0 < 1.0
    assert_short_echo(resp, "".join(names))


def test_one_megabyte_extra_key_and_content_type_not_echoed(http, plan_body):
    key = "k" * 1_000_000
    resp = http.post("/v1/plan", json={**plan_body, key: 1})
    problem = assert_problem(resp, 422, "validation_error")
    assert_short_echo(resp, key)
    assert len(problem["errors"][0]["loc"][1]) < 100
    ctype = "text/" + "x" * 6000
    resp = http.post("/v1/plan", content=b"{}", headers={"content-type": ctype})
    assert_problem(resp, 415, "unsupported_media_type")
    assert_short_echo(resp, ctype)


def test_lone_surrogate_and_bad_utf8_400(http, plan_body):
    for raw in (_text(plan_body, '"rrtconnect"', '"\\ud800"').encode(),
                json.dumps(plan_body).encode().replace(b'"rrtconnect"', b'"\xff\xfe"')):
        assert_problem(http.post("/v1/plan", content=raw, headers={"content-type": "application/json"}), 400,
                       "bad_json")


def test_memory_stays_bounded_after_every_hostile_class(hostile, http):
    """After the module's hostile requests (this test runs last), plus 5 bodies just under the cap."""
    near_cap = b'{"rgb": {"encoding": "png", "data": "' + b"A" * (19 * 1024 * 1024) + b'"}}'
    for _ in range(5):
        assert_problem(http.post("/v1/plan", content=near_cap, headers={"content-type": "application/json"}), 422,
                       "validation_error")
    peak = vm_hwm_mib(hostile.pid)
    workers = [vm_hwm_mib(p) for p in hostile.worker_pids()]
    print(f"peak RSS after the hostile classes: HTTP process {peak:.0f} MiB, worker(s) "
          f"{', '.join(f'{w:.0f}' for w in workers)} MiB")
    assert peak < 500, f"HTTP process peak RSS {peak:.0f} MiB"
    assert all(w < 1500 for w in workers), workers
    good_plan_works(http)
