"""Prometheus metrics of one app instance (its own registry, so apps never collide).

    ganplan_http_requests_total{route,method,status}   every HTTP answer
    ganplan_http_request_seconds{route}                 wall time per answer
    ganplan_plan_results_total{error_code,planner,sampler}
                                                        /v1/plan outcomes: MoveIt names on 200,
                                                        problem codes on 4xx/5xx; planner and sampler
                                                        as requested ("none" before the body parsed)
    ganplan_planning_seconds                            planning_time of 200 answers
    ganplan_stage_seconds{stage}                        decode, perception, encoding, inference, planning, total
    ganplan_in_flight / ganplan_queue_depth             admitted requests / those waiting for a worker
    ganplan_workers / ganplan_workers_ready             configured / warmed workers
    ganplan_rejected_total{reason}                      503s (overloaded, not_ready, queue_timeout)
    ganplan_worker_restarts_total{reason}               crash, timeout
    ganplan_learned_plans_total, ganplan_sampler_fallback_total, ganplan_sampler_fallback_ratio
                                                        learned-sampler plans, those that fell back to uniform
    ganplan_cancelled_total{stage}                      plans whose client left: "queued" (never ran),
                                                        "running" (ran to its own deadline)
    process_*                                           this (HTTP) process: CPU seconds, resident memory,
                                                        open fds, start time (prometheus_client's collector)
"""

from __future__ import annotations

from prometheus_client import (CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector,
                               generate_latest)

_TIME_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0)
_STAGE_BUCKETS = (0.0001, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("ganplan_http_requests", "HTTP answers", ["route", "method", "status"], registry=r)
        self.request_seconds = Histogram("ganplan_http_request_seconds", "HTTP answer wall time", ["route"],
                                         buckets=_TIME_BUCKETS, registry=r)
        self.plan_results = Counter("ganplan_plan_results", "POST /v1/plan outcomes by error code",
                                    ["error_code", "planner", "sampler"], registry=r)
        self.planning_seconds = Histogram("ganplan_planning_seconds", "planning_time of answered plans",
                                          buckets=_TIME_BUCKETS, registry=r)
        self.stage_seconds = Histogram("ganplan_stage_seconds", "per-stage time of answered plans", ["stage"],
                                       buckets=_STAGE_BUCKETS, registry=r)
        self.in_flight = Gauge("ganplan_in_flight", "admitted plan requests (running or waiting)", registry=r)
        self.queue_depth = Gauge("ganplan_queue_depth", "admitted plan requests waiting for a worker", registry=r)
        self.workers = Gauge("ganplan_workers", "configured planning workers", registry=r)
        self.workers_ready = Gauge("ganplan_workers_ready", "planning workers loaded and warmed", registry=r)
        self.rejected = Counter("ganplan_rejected", "plan requests answered 503", ["reason"], registry=r)
        self.restarts = Counter("ganplan_worker_restarts", "planning workers replaced", ["reason"], registry=r)
        self.learned = Counter("ganplan_learned_plans", "answered plans that used the learned sampler", registry=r)
        self.fallbacks = Counter("ganplan_sampler_fallback", "learned-sampler plans that fell back to uniform",
                                 registry=r)
        self.fallback_ratio = Gauge("ganplan_sampler_fallback_ratio",
                                    "fraction of learned-sampler plans that fell back (since start)", registry=r)
        self.cancelled = Counter("ganplan_cancelled", "plans whose client went away", ["stage"], registry=r)
        ProcessCollector(registry=r)
        self._learned = 0
        self._fell_back = 0

    def observe_request(self, route: str, method: str, status: int, seconds: float, code: str | None,
                        planner: str | None = None, sampler: str | None = None) -> None:
        self.requests.labels(route, method, str(status)).inc()
        self.request_seconds.labels(route).observe(seconds)
        if route == "/v1/plan" and code:
            self.plan_results.labels(code, planner or "none", sampler or "none").inc()

    def observe_plan(self, planning_time: float, timings: dict[str, float], sampler: str | None,
                     fell_back: bool | None) -> None:
        self.planning_seconds.observe(max(0.0, float(planning_time)))
        for stage, seconds in timings.items():
            self.stage_seconds.labels(stage).observe(max(0.0, float(seconds)))
        if sampler == "learned":
            self._learned += 1
            self.learned.inc()
            if fell_back:
                self._fell_back += 1
                self.fallbacks.inc()
            self.fallback_ratio.set(self._fell_back / self._learned)

    def render(self) -> bytes:
        return generate_latest(self.registry)
