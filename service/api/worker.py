"""What runs inside a planning worker process: one Pipeline per process, decode + plan.

Workers are spawned (``multiprocessing`` "spawn" context) by :mod:`service.api.pool`.
:func:`initialize` builds the process's Pipeline once (model loaded, card
checked, warmed); :func:`ping` reports whether that worked; :func:`plan` decodes
the frame (timed as ``timings["decode"]``) and plans. Bad input comes back as an
:class:`service.api.errors.Failure` (plain data) rather than an exception, so
nothing unpicklable ever crosses the process boundary.

Top-level imports are stdlib only: thread-count variables are set before numpy
and ONNX Runtime load.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_log = logging.getLogger("ganplan.worker")


@dataclass(frozen=True)
class WorkerConfig:
    model_path: str
    ort_threads: int = 1
    max_planning_time: float = 10.0
    max_image_pixels: int = 1920 * 1200
    log_level: str = "info"
    camera: dict | None = None  # the installed camera (GANPLAN_CAMERA) as on the wire; None = none installed
    border_reach: float = 0.9  # perception rule 6c (GANPLAN_BORDER_REACH)
    escape_start: bool = True  # service.escape (GANPLAN_ESCAPE_START)
    overlap: bool = True  # PipelineConfig.overlap (GANPLAN_OVERLAP)
    check_threads: int = 1  # PipelineConfig.check_threads: the most a job may use (GANPLAN_CHECK_THREADS)


@dataclass(frozen=True)
class WorkerInfo:
    pid: int
    ok: bool
    error: str | None = None
    load_seconds: float = 0.0


@dataclass(frozen=True)
class PlanJob:
    """One plan request for a worker.

    request: the validated ``PlanRequest`` (its rgb/depth ``data`` may be empty
    placeholders); rgb/depth: raw file bytes or the base64 ``str`` from JSON.
    answer_by: ``time.monotonic()`` (system-wide on Linux, so the same clock in the
    worker) by which the answer must be ready; the worker cuts the planning budget to
    what is left of it *after* decoding and perception, which only it can time.
    """

    request: Any
    rgb: bytes | str
    rgb_encoding: str
    depth: bytes | str
    depth_encoding: str
    request_id: str
    answer_by: float | None = None
    check_threads: int | None = None  # this job's share of the cores for its collision tests (None: the config's)


_state: dict[str, Any] = {"pipeline": None, "error": None, "config": None, "load_seconds": 0.0}


def initialize(config: WorkerConfig) -> None:
    """Process initializer: build and warm this worker's Pipeline. Never raises (see :func:`ping`)."""
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _exit_with_parent()
    from .logs import configure_logging

    configure_logging(config.log_level)
    _state["config"] = config
    t0 = time.perf_counter()
    try:
        from service.perception import PerceptionSettings
        from service.pipeline import Pipeline, PipelineConfig

        _state["pipeline"] = Pipeline.load(
            PipelineConfig(
                model_path=Path(config.model_path),
                ort_threads=config.ort_threads,
                max_planning_time=config.max_planning_time,
                camera=config.camera,
                perception=PerceptionSettings(border_reach=config.border_reach),
                escape_start=config.escape_start,
                overlap=config.overlap,
                check_threads=config.check_threads,
            )
        )
    except BaseException as exc:  # reported by ping(); the parent decides what to do
        _state["error"] = f"{type(exc).__name__}: {exc}"
        _log.error("worker failed to load its pipeline", exc_info=True, extra={"pid": os.getpid()})
    _state["load_seconds"] = time.perf_counter() - t0
    try:
        _warm_codec()
    except Exception:  # pragma: no cover - never fatal
        _log.warning("codec warm-up failed", exc_info=True)


def _warm_codec() -> None:
    """Import and run the decode path once, so the first request pays no import cost."""
    import io

    import numpy as np
    from PIL import Image

    from service import codec

    from . import errors  # noqa: F401  (imported on the first refused request otherwise)

    png, npy = io.BytesIO(), io.BytesIO()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(png, format="PNG")
    np.save(npy, np.zeros((8, 8), np.float32))
    codec.decode_frame(png.getvalue(), "png", npy.getvalue(), "npy_f32_m")
    png16 = io.BytesIO()
    Image.fromarray(np.zeros((8, 8), np.uint16)).save(png16, format="PNG")
    codec.decode_depth(png16.getvalue(), "png16_mm")
    jpg = io.BytesIO()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(jpg, format="JPEG")
    codec.decode_rgb(jpg.getvalue(), "jpeg")


def _exit_with_parent(poll: float = 0.5) -> None:
    """Leave when the server process is gone (even SIGKILLed): no orphaned workers."""
    import threading

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="ganplan-parent-watch", daemon=True).start()


def ping() -> WorkerInfo:
    """Is this worker's pipeline loaded and warmed?"""
    ok = _state["pipeline"] is not None
    return WorkerInfo(os.getpid(), ok, None if ok else (_state["error"] or "not initialised"), _state["load_seconds"])


def plan(job: PlanJob) -> Any:
    """Decode the frame and plan. Returns a ``PlanResponse`` or an ``errors.Failure``."""
    from service import codec

    from .errors import Failure, classify_exception

    pipeline = _state["pipeline"]
    if pipeline is None:
        return Failure("not_ready", f"worker has no pipeline: {_state['error']}")
    config: WorkerConfig = _state["config"]
    try:
        t0 = time.perf_counter()
        camera = job.request.camera
        rgb, depth = codec.decode_frame(
            job.rgb,
            job.rgb_encoding,
            job.depth,
            job.depth_encoding,
            camera_size=(camera.width, camera.height) if camera is not None else None,
            max_pixels=config.max_image_pixels,
            pool=pipeline.pool,
        )
        decode = time.perf_counter() - t0
        response = pipeline.plan(job.request, rgb, depth, request_id=job.request_id, answer_by=job.answer_by,
                                 check_threads=job.check_threads)
    except Exception as exc:
        failure = classify_exception(exc)
        if failure.code == "internal_error":
            _log.error("plan failed", exc_info=True, extra={"request_id": job.request_id, "pid": os.getpid()})
        return failure
    timings = {**dict(response.timings or {}), "decode": decode}
    if "total" in timings:
        timings["total"] = timings["total"] + decode
    return response.model_copy(update={"timings": timings, "request_id": job.request_id})
