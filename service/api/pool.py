"""The planning pool: N worker processes, bounded admission, hard time cap, crash isolation.

Each worker is its own single-process ``concurrent.futures.ProcessPoolExecutor``
(spawn context, initializer :func:`service.api.worker.initialize`: one
Pipeline per process, model loaded and warmed once). One executor per worker,
rather than one executor of N, is what keeps failures private: a worker runs
one request at a time, so when it dies (``BrokenProcessPool``) or is killed for
running past the cap, only that request fails, and only that worker is
replaced (in the background; /readyz stays ready while another worker lives).

Admission: at most ``workers + queue_size`` plan requests are admitted; the
next one is answered 503 at once with Retry-After (an estimate from recent
plan times). Admitted requests wait FIFO for an idle worker.

Hard cap (``request_timeout``, from admission, queueing included):
  * still waiting for a worker -> 503 ``queue_timeout`` (nothing ran; retry);
  * a job carries the time by which its answer is due (``PlanJob.answer_by``); the
    worker plans with what is left of it after decoding and perception, so a late
    job or a budget above the cap answers in time rather than being killed; with
    no time left it does not start (503);
  * running past the cap all the same -> the worker is killed and replaced, 504
    ``plan_timeout``.

Client gone (the route cancels ``Ticket.run``): a queued job leaves the queue and
never runs; a running one ends at its own planning deadline and its worker goes
back to the pool then (logged: ``plan finished after its client left``, with how
far past its deadline it stopped).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator

from . import worker
from .errors import ApiProblem
from .logs import get_logger
from .metrics import Metrics
from .settings import Settings

_log = get_logger("pool")
_MAX_BACKOFF = 60.0
#: Seconds a job needs before planning (decoding, perception, inference): less than this left, it is refused.
_PRE_PLANNING_MARGIN = 0.5
#: Seconds kept back after planning for building, pickling and sending the answer.
_ANSWER_MARGIN = 0.25
_MIN_BUDGET = 0.05


@dataclass(eq=False)
class _Slot:
    index: int
    executor: ProcessPoolExecutor | None = None
    pid: int | None = None
    ready: bool = False
    restarts: int = 0
    error: str | None = None
    task: asyncio.Task | None = field(default=None, repr=False)


def check_threads_share(threads: int, running: int) -> int:
    """A plan's collision-test threads when ``running`` plans (itself included) share ``threads``
    (``Settings.check_threads``): a lone plan gets them all, and together the plans never ask for more."""
    return max(1, threads // max(running, 1))


def _processes(executor: ProcessPoolExecutor | None) -> list[Any]:
    return list((getattr(executor, "_processes", None) or {}).values()) if executor is not None else []


class PlannerPool:
    """Bounded pool of planning workers. Create, ``await start()``, use ``admit()``, ``await close()``."""

    def __init__(self, settings: Settings, metrics: Metrics, model_path: Path) -> None:
        self.workers = settings.workers
        self.capacity = settings.capacity
        self.request_timeout = float(settings.request_timeout or settings.max_planning_time + 5.0)
        self.start_timeout = float(settings.worker_start_timeout)
        self.metrics = metrics
        self.config = worker.WorkerConfig(
            model_path=str(model_path),
            ort_threads=settings.ort_threads,
            max_planning_time=settings.max_planning_time,
            max_image_pixels=settings.max_image_pixels,
            log_level=settings.log_level,
            camera=dict(settings.camera.camera) if settings.camera is not None else None,
            border_reach=settings.border_reach,
            escape_start=settings.escape_start,
            overlap=settings.overlap,
            check_threads=settings.check_threads,
        )
        self._ctx = multiprocessing.get_context("spawn")
        self._slots = [_Slot(i) for i in range(self.workers)]
        self._idle: asyncio.Queue[_Slot] | None = None
        self._in_flight = 0
        self._waiting = 0
        self._ewma = 1.0  # seconds per plan, for Retry-After
        self._warmed_once = False
        self._closed = False
        self._ready_event: asyncio.Event | None = None
        metrics.workers.set(self.workers)

    # --------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Spawn every worker and warm it in the background (returns at once)."""
        self._idle = asyncio.Queue()
        self._ready_event = asyncio.Event()
        for slot in self._slots:
            slot.task = asyncio.create_task(self._warm(slot, first=True), name=f"ganplan-warm-{slot.index}")

    async def wait_ready(self, timeout: float | None = None) -> bool:
        assert self._ready_event is not None, "start() first"
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._ready_event.wait(), timeout)
        return self.ready

    async def close(self) -> None:
        self._closed = True
        for slot in self._slots:
            if slot.task is not None and not slot.task.done():
                slot.task.cancel()
        kills = [asyncio.to_thread(self._kill, slot.executor, 5.0) for slot in self._slots if slot.executor]
        for slot in self._slots:
            slot.executor, slot.ready = None, False
        await asyncio.gather(*kills, return_exceptions=True)
        self._update_gauges()

    @property
    def ready(self) -> bool:
        """All workers warmed once, and at least one is up now."""
        return self._warmed_once and not self._closed and any(s.ready for s in self._slots)

    def status(self) -> dict[str, Any]:
        errors = [f"worker {s.index}: {s.error}" for s in self._slots if s.error and not s.ready]
        return {
            "ready": self.ready,
            "workers": self.workers,
            "workers_ready": sum(s.ready for s in self._slots),
            "in_flight": self._in_flight,
            "queued": self._waiting,
            "capacity": self.capacity,
            "errors": errors,
        }

    def _new_executor(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=1, mp_context=self._ctx, initializer=worker.initialize, initargs=(self.config,)
        )

    @staticmethod
    def _kill(executor: ProcessPoolExecutor | None, join: float = 0.0) -> None:
        procs = _processes(executor)
        for p in procs:
            with contextlib.suppress(Exception):
                if p.is_alive():
                    p.kill()
        if executor is not None:
            with contextlib.suppress(Exception):
                executor.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(join)

    async def _warm(self, slot: _Slot, first: bool = False) -> None:
        """Start a worker in ``slot`` and wait for its pipeline; retry with backoff until it works."""
        backoff = 1.0
        while not self._closed:
            t0 = time.perf_counter()
            executor = slot.executor = self._new_executor()
            try:
                info = await asyncio.wait_for(asyncio.wrap_future(executor.submit(worker.ping)), self.start_timeout)
            except asyncio.CancelledError:
                await asyncio.to_thread(self._kill, executor, 2.0)
                raise
            except Exception as exc:  # BrokenProcessPool, TimeoutError, spawn failures
                info = worker.WorkerInfo(pid=-1, ok=False, error=f"{type(exc).__name__}: {exc}")
            if info.ok and not self._closed:
                slot.pid, slot.ready, slot.error = info.pid, True, None
                assert self._idle is not None
                self._idle.put_nowait(slot)
                _log.info("worker ready", extra={"worker": slot.index, "pid": info.pid,
                                                 "load_seconds": round(info.load_seconds, 3),
                                                 "seconds": round(time.perf_counter() - t0, 3)})
                if not self._warmed_once and all(s.ready for s in self._slots):
                    self._warmed_once = True
                    assert self._ready_event is not None
                    self._ready_event.set()
                    _log.info("pool ready", extra={"workers": self.workers, "capacity": self.capacity})
                self._update_gauges()
                return
            slot.error = info.error
            await asyncio.to_thread(self._kill, executor, 2.0)
            slot.executor = None
            _log.error("worker failed to start; retrying", extra={"worker": slot.index, "error": info.error,
                                                                   "retry_in": backoff})
            await asyncio.sleep(backoff)
            backoff = min(_MAX_BACKOFF, backoff * 2)

    def _replace(self, slot: _Slot, reason: str, request_id: str | None = None) -> None:
        """Kill the worker in ``slot`` (if still alive) and start a fresh one in the background."""
        old, slot.executor, slot.ready = slot.executor, None, False
        slot.restarts += 1
        self.metrics.restarts.labels(reason).inc()
        _log.error("worker replaced", extra={"worker": slot.index, "pid": slot.pid, "reason": reason,
                                             "request_id": request_id})
        self._kill(old)
        self._update_gauges()
        if not self._closed:
            slot.task = asyncio.create_task(self._warm(slot), name=f"ganplan-warm-{slot.index}")

    def _release(self, slot: _Slot) -> None:
        if self._closed or slot.executor is None:
            return
        assert self._idle is not None
        self._idle.put_nowait(slot)

    def _alive(self, slot: _Slot) -> bool:
        procs = _processes(slot.executor)
        return bool(procs) and all(p.is_alive() for p in procs) and not getattr(slot.executor, "_broken", False)

    def _update_gauges(self) -> None:
        self.metrics.in_flight.set(self._in_flight)
        self.metrics.queue_depth.set(self._waiting)
        self.metrics.workers_ready.set(sum(s.ready for s in self._slots))

    def retry_after(self) -> int:
        """Seconds a refused client should wait: the queue ahead of it at recent plan speed."""
        up = max(1, sum(s.ready for s in self._slots))
        return int(min(30, max(1, math.ceil(self._ewma * (self._in_flight + 1) / up))))

    # --------------------------------------------------------------- requests

    @contextlib.asynccontextmanager
    async def admit(self) -> AsyncIterator["Ticket"]:
        """Admit one plan request or raise a 503 ``ApiProblem`` (``not_ready`` / ``overloaded``)."""
        if not self.ready:
            self.metrics.rejected.labels("not_ready").inc()
            raise ApiProblem("not_ready", "planning workers are still loading (see /readyz)",
                             headers={"Retry-After": "5"})
        if self._in_flight >= self.capacity:
            self.metrics.rejected.labels("overloaded").inc()
            raise ApiProblem(
                "overloaded",
                f"all {self.workers} workers are busy and {self.capacity - self.workers} requests are queued",
                headers={"Retry-After": str(self.retry_after())},
            )
        self._in_flight += 1
        self._update_gauges()
        try:
            yield Ticket(self, asyncio.get_running_loop().time() + self.request_timeout)
        finally:
            self._in_flight -= 1
            self._update_gauges()

    async def _run(self, job: worker.PlanJob, deadline: float) -> Any:
        loop = asyncio.get_running_loop()
        assert self._idle is not None
        slot: _Slot | None = None
        self._waiting += 1
        self._update_gauges()
        try:
            while slot is None:
                remaining = deadline - loop.time()
                try:
                    slot = await asyncio.wait_for(self._idle.get(), timeout=max(0.0, remaining))
                except TimeoutError:
                    self.metrics.rejected.labels("queue_timeout").inc()
                    raise ApiProblem(
                        "queue_timeout",
                        f"no planning worker became free within the {self.request_timeout:g} s request limit",
                        headers={"Retry-After": str(self.retry_after())},
                    ) from None
                if not self._alive(slot):  # died while idle: replace it, take the next one
                    self._replace(slot, "crash")
                    slot = None
        except asyncio.CancelledError:
            if slot is not None:
                self._release(slot)
            self.metrics.cancelled.labels("queued").inc()
            _log.info("queued plan dropped: its client left", extra={"request_id": job.request_id})
            raise
        finally:
            self._waiting -= 1
            self._update_gauges()

        left = deadline - loop.time() - _PRE_PLANNING_MARGIN
        if left < _MIN_BUDGET:  # started too late to plan at all
            self._release(slot)
            self.metrics.rejected.labels("queue_timeout").inc()
            raise ApiProblem("queue_timeout", f"no time left to plan within the {self.request_timeout:g} s "
                             "request limit after waiting for a worker",
                             headers={"Retry-After": str(self.retry_after())})
        # The worker plans with what is left of this after decoding and perception (it alone times those):
        # a budget above the hard cap is cut to fit and answered, not killed at the cap.
        running = self.workers - self._idle.qsize()  # plans running now, this one included
        job = dataclasses.replace(job, answer_by=time.monotonic() + (deadline - loop.time()) - _ANSWER_MARGIN,
                                  check_threads=check_threads_share(self.config.check_threads, running))
        budget = min(float(job.request.allowed_planning_time), deadline - loop.time() - _ANSWER_MARGIN)  # at most

        t0 = loop.time()
        try:
            assert slot.executor is not None
            cfut = slot.executor.submit(worker.plan, job)
        except (BrokenProcessPool, RuntimeError):
            self._replace(slot, "crash", job.request_id)
            raise ApiProblem("worker_crashed", "the planning worker died; it is being replaced") from None
        afut = asyncio.wrap_future(cfut)
        afut.add_done_callback(lambda f: f.cancelled() or f.exception())  # retrieved, never "unhandled"
        try:
            result = await asyncio.wait_for(asyncio.shield(afut), timeout=max(0.0, deadline - loop.time()))
        except TimeoutError:
            self._replace(slot, "timeout", job.request_id)
            raise ApiProblem(
                "plan_timeout",
                f"the plan ran past the {self.request_timeout:g} s request limit; its worker was stopped",
            ) from None
        except BrokenProcessPool:
            self._replace(slot, "crash", job.request_id)
            raise ApiProblem(
                "worker_crashed", "the planning worker handling this request died; it has been replaced"
            ) from None
        except asyncio.CancelledError:
            # The caller went away; the worker ends this job at its own deadline, then goes back to the pool.
            self.metrics.cancelled.labels("running").inc()
            t_cancel = loop.time()

            def _after(f: asyncio.Future, s: _Slot = slot) -> None:
                broken = not f.cancelled() and isinstance(f.exception(), BrokenProcessPool)
                self._replace(s, "crash") if broken else self._release(s)
                self._log_abandoned(job, f, budget, t0, t_cancel, loop.time())

            afut.add_done_callback(_after)
            raise
        except BaseException:
            self._release(slot)
            raise
        self._release(slot)
        self._ewma = 0.8 * self._ewma + 0.2 * (loop.time() - t0)
        return result

    @staticmethod
    def _log_abandoned(job: worker.PlanJob, f: asyncio.Future, budget: float, t_submit: float, t_cancel: float,
                       t_done: float) -> None:
        """Log how far past its deadline a job whose client left went on.

        The job's deadline is when its planner started (after decoding, perception, inference) plus its
        budget. ``planning_overrun_ms``: the planner's own time past its budget; ``stopped_after_deadline_ms``:
        when this process saw the job end, past that deadline (worker start-up and the answer's way back
        included, so an upper bound)."""
        extra: dict[str, Any] = {"request_id": job.request_id, "budget": round(budget, 4),
                                 "seconds_after_cancel": round(t_done - t_cancel, 4)}
        result = None if f.cancelled() or f.exception() is not None else f.result()
        timings = getattr(result, "timings", None) or {}
        planning = getattr(result, "planning_time", None)
        if planning is not None and "total" in timings:
            before_planner = timings["total"] - planning
            extra["planning_overrun_ms"] = round(1e3 * (planning - budget), 2)
            extra["stopped_after_deadline_ms"] = round(1e3 * (t_done - t_submit - before_planner - budget), 2)
        _log.info("plan finished after its client left", extra=extra)


@dataclass(frozen=True)
class Ticket:
    """An admitted request: run its job before ``deadline`` (event-loop time)."""

    pool: PlannerPool
    deadline: float

    async def run(self, job: worker.PlanJob) -> Any:
        """A ``PlanResponse`` or an ``errors.Failure``; raises ``ApiProblem`` for 5xx outcomes."""
        return await self.pool._run(job, self.deadline)
