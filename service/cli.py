"""``ganplan``: the command line.

    ganplan serve   run the HTTP service (uvicorn + service.api.app.create_app)
    ganplan plan    plan one problem file (scene or frame)   (service.cli_plan.main)
    ganplan bench   run a benchmark under benchmarks/        (service.cli_bench.main)
    ganplan check   robot, collision and model-card checks   (service.cli_check.main)

``serve`` options default to the ``GANPLAN_*`` environment (see
``service.api.settings.Settings``); an option given on the command line wins.
The other subcommands hand their arguments to ``main(argv) -> int`` of their
module, imported only when used.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from typing import Sequence

_DELEGATED = {
    "plan": ("service.cli_plan", "plan one problem from a JSON file (scene or RGB-D frame) and print the result"),
    "bench": ("service.cli_bench", "run a benchmark: collision, perception, request, planner, oracle or all"),
    "check": ("service.cli_check", "check the robot, collision checking (exact vs fast) and the model card"),
}

# option -> (Settings field, type, help)
_SERVE_OPTIONS: list[tuple[str, str, type, str]] = [
    ("--host", "host", str, "interface to listen on; 0.0.0.0 listens on all"),
    ("--port", "port", int, "TCP port"),
    ("--workers", "workers", int, "planning worker processes (one per core by default); each loads the model once"),
    ("--queue-size", "queue_size", int, "requests that may wait for a busy worker; beyond workers + queue-size "
                                        "the service answers 503 with Retry-After at once"),
    ("--model-path", "model_path", str, "ONNX generator file (its model card must match the robot)"),
    ("--ort-threads", "ort_threads", int, "ONNX Runtime threads per worker"),
    ("--max-body-bytes", "max_body_bytes", int, "request body cap in bytes (413 above it)"),
    ("--max-image-pixels", "max_image_pixels", int, "pixel cap per image (422 above it)"),
    ("--max-planning-time", "max_planning_time", float, "cap on a request's allowed_planning_time, seconds"),
    ("--request-timeout", "request_timeout", float, "hard wall-clock cap per plan request, seconds, queueing "
                                                    "included (503 while queued, 504 while running)"),
    ("--body-timeout", "body_timeout", float, "seconds a request body may take to arrive after its headers "
                                              "(408 after; slow uploads never hold a planning slot)"),
    ("--border-reach", "border_reach", float, "perception rule 6c, metres: out-of-view space this near an obstacle "
                                              "the image's edge cuts is occupied (0: off, for a camera that sees "
                                              "the arm's whole workspace)"),
    ("--escape-start", "escape_start", str, "true | false: a start that touches perceived voxels (not the robot's own "
                                            "bodies) is left by a short certified step instead of refused"),
    ("--overlap", "overlap", str, "true | false: a worker runs the generator and perception's trim on a second thread "
                                  "while perception works out the hidden space (less time before planning)"),
    ("--log-level", "log_level", str, "critical | error | warning | info | debug"),
    ("--camera", "camera", str, "the installed (calibrated) camera: a JSON file or inline JSON with the wire's camera "
                                "fields (width, height, k, pose); requests without `camera` use it, and without it "
                                "they are answered 422"),
]
_FLAGS = {field: flag for flag, field, _, _ in _SERVE_OPTIONS}


def _env_name(field: str) -> str:
    return f"GANPLAN_{field.upper()}"


def _add_serve(sub: argparse._SubParsersAction) -> None:
    from service.api.settings import Settings  # noqa: F401  (fail here, clearly, if deps are missing)

    defaults = _current_defaults()
    p = sub.add_parser(
        "serve",
        help="run the HTTP planning service",
        description="Run the GANPlan HTTP service with uvicorn. Every option defaults to its GANPLAN_* "
        "environment variable, else to the value shown. The bearer token is read from GANPLAN_TOKEN or "
        "--token-file only (never the command line, where other users could see it).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for flag, field, typ, text in _SERVE_OPTIONS:
        shown = defaults.get(field, "?")
        p.add_argument(flag, dest=field, type=typ, default=None, metavar=field.upper().replace("_", "-"),
                       help=f"{text} [env {_env_name(field)}; now {shown}]")
    p.add_argument("--token-file", default=None, metavar="PATH",
                   help="file holding the bearer token required on /v1/* [env GANPLAN_TOKEN; "
                        f"now {'set' if defaults.get('token') else 'unset: no auth'}]")
    p.set_defaults(func=serve)


def _current_defaults() -> dict[str, object]:
    from service.api.settings import Settings

    try:
        s = Settings()
    except Exception:  # bad environment: serve() reports it properly
        return {}
    values = s.model_dump()
    values["model_path"] = s.resolved_model_path()
    values["token"] = s.token is not None
    values["camera"] = s.camera.source if s.camera is not None else "unset"
    return values


def serve(args: argparse.Namespace) -> int:
    """Build Settings from env + options, print the URL, run uvicorn until interrupted."""
    import uvicorn
    from pydantic import ValidationError

    from service.api.app import create_app
    from service.api.logs import uvicorn_log_config
    from service.api.settings import Settings

    overrides = {field: getattr(args, field) for _, field, _, _ in _SERVE_OPTIONS if getattr(args, field) is not None}
    if args.token_file:
        try:
            overrides["token"] = open(args.token_file, encoding="utf-8").read().strip()
        except OSError as exc:
            print(f"ganplan serve: cannot read --token-file: {exc}", file=sys.stderr)
            return 2
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        for line in _setting_errors(exc):
            print(f"ganplan serve: {line}", file=sys.stderr)
        return 2
    model = settings.resolved_model_path()
    if not model.is_file():
        print(f"ganplan serve: model file not found: {model} (set GANPLAN_MODEL_PATH or --model-path)",
              file=sys.stderr)
        return 2
    try:  # a corrupt or mismatched model: one line, exit 2, no server ever started (never ready)
        from service.api.app import load_card

        load_card(settings)
    except Exception as exc:  # noqa: BLE001 - ModelLoadError, ModelMismatch, CardError, ...
        print(f"ganplan serve: cannot serve model {model}: {type(exc).__name__}: {' '.join(str(exc).split())[:500]}",
              file=sys.stderr)
        return 2
    shown_host = "127.0.0.1" if settings.host in ("0.0.0.0", "") else settings.host
    shown_host = f"[{shown_host}]" if ":" in shown_host else shown_host
    print(f"GANPlan: serving {model.name} on http://{shown_host}:{settings.port} "
          f"(docs /docs, ready /readyz; {settings.workers} workers, queue {settings.queue_size}"
          f"{', bearer auth on' if settings.token else ''})", flush=True)
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,
        proxy_headers=False,
        server_header=False,
        timeout_graceful_shutdown=graceful_shutdown_seconds(settings),
    )
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 3


def graceful_shutdown_seconds(settings) -> int:
    """Seconds SIGTERM waits for in-flight requests: a body still arriving, then its plan (15 + 10 + 1 = 26 s by
    default). deploy/compose.yaml (stop_grace_period) and deploy/k8s (terminationGracePeriodSeconds) give 30 s."""
    return int(math.ceil(float(settings.request_timeout or 15) + float(settings.body_timeout))) + 1


def _setting_errors(exc) -> list[str]:
    """One line per invalid setting: ``invalid setting GANPLAN_X (--x): why`` (no input echoed: it may be a secret)."""
    lines = []
    for err in exc.errors(include_url=False, include_input=False):
        field = str(err["loc"][0]) if err.get("loc") else ""
        cause = (err.get("ctx") or {}).get("error")
        msg = str(cause) if err.get("type") == "value_error" and cause is not None else str(err["msg"])
        flag = f" ({_FLAGS[field]})" if field in _FLAGS else ""
        name = _env_name(field) if field else "settings"
        lines.append("invalid setting " + name + flag + ": " + " ".join(msg.split()))
    return lines


def _delegate(name: str, argv: Sequence[str]) -> int:
    module_name = _DELEGATED[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"ganplan {name}: not available in this build ({module_name} is missing)", file=sys.stderr)
        return 2
    return int(module.main(list(argv)) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ganplan",
        description="GANPlan: learned motion planning service for Baxter's right arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_serve(sub)
    for name, (_, text) in _DELEGATED.items():
        p = sub.add_parser(name, help=text, add_help=False,
                           description=f"{text}. Arguments are handed to {_DELEGATED[name][0]}.main().")
        p.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        p.set_defaults(func=lambda a, _name=name: _delegate(_name, a.args))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] in _DELEGATED:  # pass everything (including --help) through untouched
        return _delegate(argv[0], argv[1:])
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
