"""The serving image and the deployment files, built and run for real with podman
(scripts/container_build.sh).

TestImage: builds the image (a local debootstrap base unless BASE_IMAGE is set), starts one
container on 127.0.0.1, plans one request through it with the client, checks it runs as
non-root without torch and that its HEALTHCHECK passes, then removes that container.

TestCompose: ``podman-compose -f deploy/compose.yaml up -d`` with that image (own project
name, a free loopback port): the example controller waits for readiness, plans through the
service and exits 0; plans from the host through the published port; a graceful stop
(``podman-compose stop``, i.e. SIGTERM and stop_grace_period) with a plan in flight; down.

TestKube: ``podman kube play`` of deploy/k8s's ConfigMap, Deployment and Service, rendered as
kustomize would (the image) plus what podman needs on one host (one replica, a loopback host
port: podman 4.3 publishes every containerPort on the host, so two replicas collide);
time to ready against the startup probe's budget, probe answers under load within their
timeoutSeconds, the liveness probe as podman converted it, a graceful stop within
terminationGracePeriodSeconds with a plan in flight; ``podman kube down``.

The image is built once per module. Without podman: installed via apt-get in CI as root
(CI=true), otherwise skipped; skipped too, with podman's own error, only when podman cannot
start a trivial container here. Containers, pods, networks and volumes a test made are
removed by that test (and only those).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from ganplan_client import Client, MoveItErrorCode

from .conftest import free_port, installed_camera

pytestmark = [pytest.mark.container, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "container_build.sh"
SAMPLE = ROOT / "examples" / "sample_frame.npz"
SHIPPED_MODEL = ROOT / "service" / "models" / "ganplan.onnx"
COMPOSE = ROOT / "deploy" / "compose.yaml"
K8S = ROOT / "deploy" / "k8s"
IMAGE = os.environ.get("GANPLAN_IMAGE", "localhost/ganplan:dev")
LOCAL_BASE = "localhost/ganplan-base:bookworm"
FIGURES: dict[str, float] = {}  # printed as "[deploy] name = value" (benchmarks/RESULTS.md, Deployment)


def _sh(*args: str, timeout: float = 60, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "HOST_PYTHON": sys.executable, **(env or {})}
    proc = subprocess.run(
        ["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, env=env
    )
    if check and proc.returncode != 0:
        pytest.fail(f"container_build.sh {' '.join(args)} failed ({proc.returncode}):\n"
                    f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def _ensure_podman() -> None:
    if shutil.which("podman"):
        return
    if os.environ.get("CI") == "true" and os.geteuid() == 0:
        subprocess.run(["apt-get", "update", "-qq"], check=True, timeout=600)
        subprocess.run(
            # netavark + aardvark-dns: compose's services find each other by name; iptables: published ports
            ["apt-get", "install", "-y", "-qq", "podman", "buildah", "runc", "debootstrap", "netavark",
             "aardvark-dns", "iptables"],
            check=True, timeout=1200, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )
        return
    pytest.skip("podman is not installed (apt-get install podman buildah runc debootstrap; "
                "CI=true as root installs it)")


def _podman(*args: str, timeout: float = 60, check: bool = True) -> subprocess.CompletedProcess:
    return _sh("podman", *args, timeout=timeout, check=check)


def _ensure_podman_runs(base: str) -> None:
    """Skip (podman's own words) only when podman cannot start a trivial container here at all."""
    proc = _podman("run", "--rm", "--network", "none", base, "true", timeout=300, check=False)
    if proc.returncode != 0:
        err = " ".join((proc.stderr or proc.stdout).split())[-600:]
        pytest.skip(f"podman cannot start a trivial container here ({base}: exit {proc.returncode}): {err}")


def _figure(name: str, value: float) -> None:
    FIGURES[name] = round(float(value), 3)
    print(f"[deploy] {name} = {value:.3f}")


@pytest.fixture(scope="module")
def image() -> dict:
    _ensure_podman()
    if not os.environ.get("BASE_IMAGE"):
        if os.geteuid() != 0 or not shutil.which("debootstrap"):
            pytest.skip("no BASE_IMAGE given and no root + debootstrap to make a local base")
        _sh("base", timeout=1200)
    _ensure_podman_runs(os.environ.get("BASE_IMAGE") or LOCAL_BASE)
    t0 = time.monotonic()
    _sh("build", timeout=1800)
    build_s = time.monotonic() - t0
    size = int(_sh("size").stdout.strip())
    print(f"\nimage built in {build_s:.0f} s, size {size / 1e6:.0f} MB")
    return {"build_s": build_s, "size": size}


@pytest.fixture(scope="class")
def container(image, model_path):
    name = f"ganplan-test-{uuid.uuid4().hex[:8]}"
    port = free_port()
    # the installed camera (inline JSON): requests without `camera` are perceived from it
    extra: list[str] = ["-e", f"GANPLAN_CAMERA={json.dumps(installed_camera())}"]
    if Path(model_path).resolve() != SHIPPED_MODEL.resolve():
        # no model shipped in service/models yet: serve the test model (tests/conftest.py)
        extra += ["-v", f"{Path(model_path).resolve()}:/models/model.onnx:ro",
                  "-e", "GANPLAN_MODEL_PATH=/models/model.onnx"]
    _sh("run", name, str(port), *extra)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 180
        with Client(url, timeout=5, max_retries=0) as client:
            while not client.ready():
                state = _sh("podman", "inspect", "--format", "{{.State.Status}}", name).stdout.strip()
                if state != "running" or time.monotonic() > deadline:
                    logs = _sh("podman", "logs", "--tail", "60", name, check=False)
                    pytest.fail(f"container {state}, not ready:\n{logs.stdout}\n{logs.stderr}")
                time.sleep(1)
        yield {"name": name, "url": url}
    finally:
        _sh("rm", name, check=False)


def _frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    with np.load(SAMPLE) as f:  # shipped with the repository: a missing file is a failure
        return f["rgb"], f["depth"].astype(np.float32), f["start"], f["goal"]


class TestImage:
    def test_image_plans_through_client(self, container):
        rgb, depth, start, goal = _frame()
        with Client(container["url"], timeout=60) as client:
            assert client.health().status
            card = client.model()
            result = client.plan(rgb, depth, start, goal, time=5.0, seed=1)  # no camera: the installed one
        assert len(card.joint_names) == 7
        assert card.installed_camera == installed_camera()
        assert result.error_code is MoveItErrorCode.SUCCESS, result.response
        assert result.ok and result.positions.shape[1] == 7
        assert np.allclose(result.positions[0], start, atol=1e-6)
        assert np.allclose(result.positions[-1], goal, atol=1e-6)

    def test_runs_as_non_root_without_torch(self, container):
        uid = _sh("podman", "exec", container["name"], "id", "-u").stdout.strip()
        assert uid.isdigit() and int(uid) != 0
        probe = "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)"
        assert _sh("podman", "exec", container["name"], "python3", "-c", probe, check=False).returncode == 0

    def test_healthcheck_configured_and_passing(self, container):
        hc = _sh("podman", "image", "inspect", "--format", "{{json .Config.Healthcheck}}",
                 IMAGE).stdout
        assert "/healthz" in hc, hc
        assert _sh("podman", "healthcheck", "run", container["name"], check=False).returncode == 0


# --------------------------------------------------------------------------- helpers: probes, in-flight stop


def _get(url: str, path: str, timeout: float) -> tuple[int | None, float, dict]:
    """(status or None when no answer, seconds, JSON body or {}) of one GET, as a kubelet probe sees it."""
    import httpx

    t = time.monotonic()
    try:
        r = httpx.get(url + path, timeout=timeout)
    except httpx.HTTPError:
        return None, time.monotonic() - t, {}
    try:
        body = r.json()
    except ValueError:
        body = {}
    return r.status_code, time.monotonic() - t, body if isinstance(body, dict) else {}


def _poll_ready(url: str, timeout: float, alive=None, step: float = 0.25) -> dict:
    """Seconds from now until /healthz, then /readyz, first answer 200 (polled every ``step`` s)."""
    t0 = time.monotonic()
    out: dict = {"healthz": None, "readyz": None}
    while time.monotonic() - t0 < timeout:
        if out["healthz"] is None and _get(url, "/healthz", 1.0)[0] == 200:
            out["healthz"] = time.monotonic() - t0
        if _get(url, "/readyz", 1.0)[0] == 200:
            out["readyz"] = time.monotonic() - t0
            out["healthz"] = out["healthz"] if out["healthz"] is not None else out["readyz"]
            return out
        if alive is not None and not alive():
            break
        time.sleep(step)
    return out


def _state(name: str) -> dict:
    fmt = '{"status": "{{.State.Status}}", "exit": {{.State.ExitCode}}, "restarts": {{.RestartCount}}}'
    return json.loads(_podman("inspect", "--format", fmt, name).stdout)


def _logs(name: str, tail: int = 80) -> str:
    proc = _podman("logs", "--tail", str(tail), name, check=False)
    return "\n".join(line for line in (proc.stdout + proc.stderr).splitlines() if "telemetry" not in line)


def _stop_with_plan_in_flight(url: str, stop: list[str], env: dict | None = None, plan_time: float = 6.0) -> dict:
    """Start an RRT* plan that uses its whole budget, stop the service once it is admitted, and time both.

    Returns the plan's result (or error), when it answered and when the stop command returned
    (seconds after the stop began), and how soon /readyz stopped answering 200 (out of rotation).
    """
    rgb, depth, start, goal = _frame()
    box: dict = {}

    def plan() -> None:
        try:
            with Client(url, timeout=plan_time + 40, max_retries=0) as c:
                box["result"] = c.plan(rgb, depth, start, goal, planner="rrtstar", time=plan_time, seed=3)
        except Exception as exc:  # noqa: BLE001 - reported by the test
            box["error"] = repr(exc)
        box["done"] = time.monotonic()

    worker = threading.Thread(target=plan, daemon=True)
    worker.start()
    deadline = time.monotonic() + 20
    while _get(url, "/readyz", 2.0)[2].get("in_flight", 0) < 1:
        assert time.monotonic() < deadline and worker.is_alive(), f"plan never admitted: {box}"
        time.sleep(0.05)
    time.sleep(0.5)  # the plan is running in a worker now
    t_term = time.monotonic()
    proc = subprocess.Popen(["bash", str(SCRIPT), *stop], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "HOST_PYTHON": sys.executable, **(env or {})})
    unready = None
    while proc.poll() is None and time.monotonic() - t_term < 120:
        if unready is None and _get(url, "/readyz", 0.5)[0] != 200:
            unready = time.monotonic() - t_term
        time.sleep(0.1)
    out = proc.communicate(timeout=120)[0]
    t_stopped = time.monotonic()
    worker.join(timeout=60)
    return {
        "result": box.get("result"), "error": box.get("error"), "stop_rc": proc.returncode, "stop_out": out,
        "answered_s": box["done"] - t_term if "done" in box else None,
        "stop_s": t_stopped - t_term, "unready_s": unready,
    }


def _seconds(value) -> float:
    return float(str(value).rstrip("s"))


def _plan_latencies(url: str, n: int = 5) -> list[float]:
    rgb, depth, start, goal = _frame()
    out = []
    with Client(url, timeout=60, max_retries=0) as client:
        for seed in range(1, n + 1):
            t = time.monotonic()
            result = client.plan(rgb, depth, start, goal, time=5.0, seed=seed)  # the installed camera
            out.append(time.monotonic() - t)
            assert result.error_code is MoveItErrorCode.SUCCESS, result.response
    return out


def _assert_drained(stop: dict, grace: float) -> None:
    assert stop["error"] is None, f"the in-flight plan failed during the stop: {stop}"
    # answered, not dropped: RRT* plans for its whole budget, and on a loaded machine it may not find a path
    assert stop["result"].error_code in (MoveItErrorCode.SUCCESS, MoveItErrorCode.TIMED_OUT), stop["result"].response
    assert stop["stop_rc"] == 0, stop["stop_out"]
    assert stop["answered_s"] is not None and stop["answered_s"] <= stop["stop_s"] + 0.5, stop
    assert stop["stop_s"] < grace, f"stop took {stop['stop_s']:.1f} s, grace period {grace:.0f} s: {stop}"
    assert stop["unready_s"] is not None and stop["unready_s"] < stop["answered_s"], \
        f"/readyz kept answering 200 while draining: {stop}"


# --------------------------------------------------------------------------- compose


@pytest.fixture(scope="class")
def compose(image):
    """``podman-compose up -d`` of deploy/compose.yaml with the test image; down at the end (also on failure)."""
    assert SHIPPED_MODEL.is_file(), "the compose file serves the image's shipped model"
    project = f"ganplan-test-{uuid.uuid4().hex[:8]}"
    port = free_port()
    env = {"GANPLAN_IMAGE": IMAGE, "GANPLAN_HOST_PORT": str(port), "CONTROLLER_ITERATIONS": "2",
           "CONTROLLER_PERIOD": "0", "CONTROLLER_EXECUTE_MAX": "0.5",
           "CONTROLLER_PLANNING_TIME": "5"}  # RRT answers at its first path; 5 s is headroom for a busy CI
    cmd = ["compose", "-p", project, "-f", str(COMPOSE)]
    names = {}

    def ps(service: str | None = None) -> list[str]:
        filters = ["--filter", f"label=io.podman.compose.project={project}"]
        if service:
            filters += ["--filter", f"label=com.docker.compose.service={service}"]
        return _podman("ps", "-a", *filters, "--format", "{{.Names}}").stdout.split()

    t0 = time.monotonic()
    try:
        up = _sh(*cmd, "up", "-d", "--no-build", timeout=300, env=env)
        up_s = time.monotonic() - t0
        names = {svc: (ps(svc) or [""])[0] for svc in ("planner", "controller")}
        assert all(names.values()), f"podman-compose up made {ps()}:\n{up.stdout}\n{up.stderr}"
        url = f"http://127.0.0.1:{port}"
        ready = _poll_ready(url, 180, alive=lambda: _state(names["planner"])["status"] == "running")
        if ready["readyz"] is None:
            pytest.fail(f"planner not ready: {_state(names['planner'])}\n{_logs(names['planner'])}")
        _figure("compose_up_s", up_s)
        _figure("compose_healthz_s", ready["healthz"] + up_s)
        _figure("compose_ready_s", ready["readyz"] + up_s)
        yield {"project": project, "cmd": cmd, "env": env, "url": url, "names": names, "ps": ps}
    finally:
        _sh(*cmd, "down", timeout=180, check=False, env=env)


class TestCompose:
    def test_controller_waits_for_readiness_plans_and_exits_0(self, compose):
        name = compose["names"]["controller"]
        deadline = time.monotonic() + 240
        while (state := _state(name))["status"] != "exited" and state["restarts"] == 0:
            assert time.monotonic() < deadline, f"controller still {state}:\n{_logs(name)}"
            time.sleep(0.5)
        logs = _logs(name)
        assert state["exit"] == 0 and state["restarts"] == 0, f"controller {state}:\n{logs}"
        assert "ready after" in logs and "plan 1: " in logs and "plan 2: " in logs, logs
        assert "done: 2 of 2 plans succeeded" in logs, logs
        waited = float(logs.split("ready after ")[1].split(" s")[0])
        planned = [float(line.split("(total ")[1].split(" s)")[0]) for line in logs.splitlines() if "(total " in line]
        _figure("compose_controller_waited_for_ready_s", waited)
        _figure("compose_controller_plan_total_s_max", max(planned))

    def test_plans_through_the_published_port(self, compose):
        with Client(compose["url"], timeout=10) as client:
            card = client.model()
        assert card.installed_camera == json.loads((ROOT / "deploy" / "camera.json").read_text())
        lat = _plan_latencies(compose["url"])
        _figure("compose_plan_latency_s_median", float(np.median(lat)))
        _figure("compose_plan_latency_s_max", max(lat))

    def test_graceful_stop_drains_the_in_flight_plan(self, compose):
        spec = yaml.safe_load(COMPOSE.read_text())["services"]["planner"]
        grace = _seconds(spec["stop_grace_period"])
        stop = _stop_with_plan_in_flight(compose["url"], [*compose["cmd"], "stop", "planner"], env=compose["env"])
        state = _state(compose["names"]["planner"])
        _figure("compose_stop_s", stop["stop_s"])
        _figure("compose_stop_plan_answered_s", stop["answered_s"] or -1)
        _figure("compose_stop_unready_s", stop["unready_s"] or -1)
        _assert_drained(stop, grace)
        assert state["status"] == "exited" and state["exit"] == 0, f"planner {state} (137 = SIGKILL)"

    def test_down_removes_the_project(self, compose):
        t0 = time.monotonic()
        _sh(*compose["cmd"], "down", timeout=180, env=compose["env"])
        _figure("compose_down_s", time.monotonic() - t0)
        assert compose["ps"]() == []
        nets = _podman("network", "ls", "--format", "{{.Name}}").stdout.split()
        assert f"{compose['project']}_default" not in nets


# --------------------------------------------------------------------------- kube play


def _k8s_docs() -> list[dict]:
    """The documents `kubectl apply -k deploy/k8s` applies, in kustomization order."""
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    docs = []
    for res in kust["resources"]:
        docs += [d for d in yaml.safe_load_all((K8S / res).read_text()) if d]
    return docs


@pytest.fixture(scope="class")
def kube(image, tmp_path_factory):
    """``podman kube play`` of the kustomization's manifests, rendered for one podman host; ``kube down`` at the end.

    Changed in the copy: the image (kustomize's images: would), the Deployment's name (so it
    cannot collide with a person's), one replica and a loopback hostPort on the http port
    (podman 4.3 publishes every containerPort on the host's 0.0.0.0, so a second replica fails
    with "address already in use"). Everything else is played as written.
    """
    docs = _k8s_docs()
    by_kind = {d["kind"]: d for d in docs}
    dep = by_kind["Deployment"]
    pod_spec = dep["spec"]["template"]["spec"]
    ctr = pod_spec["containers"][0]
    port = free_port()
    deploy_name = f"ganplan-test-{uuid.uuid4().hex[:8]}"
    rendered = json.loads(json.dumps(docs))
    for d in rendered:
        if d["kind"] == "Deployment":
            d["metadata"]["name"] = deploy_name
            d["spec"]["replicas"] = 1
            c = d["spec"]["template"]["spec"]["containers"][0]
            c["image"] = IMAGE
            http = next(p for p in c["ports"] if p.get("name") == "http")
            http.update(hostPort=port, hostIP="127.0.0.1")
    path = tmp_path_factory.mktemp("kube") / "ganplan.yaml"
    path.write_text(yaml.safe_dump_all(rendered, sort_keys=False))
    volumes = [v["configMap"]["name"] for v in pod_spec["volumes"] if "configMap" in v]
    for vol in volumes:  # a ConfigMap volume left by an earlier play would keep its old contents
        _podman("volume", "rm", vol, check=False)
    t0 = time.monotonic()
    try:
        play = _podman("kube", "play", str(path), timeout=300)
        play_s = time.monotonic() - t0
        pods = _podman("pod", "ps", "--filter", f"name={deploy_name}", "--format", "{{.Name}}").stdout.split()
        assert len(pods) == 1, f"kube play made pods {pods}:\n{play.stdout}\n{play.stderr}"
        name = f"{pods[0]}-{ctr['name']}"
        url = f"http://127.0.0.1:{port}"
        ready = _poll_ready(url, 180, alive=lambda: _state(name)["status"] == "running")
        if ready["readyz"] is None:
            pytest.fail(f"pod not ready: {_state(name)}\n{_logs(name)}")
        _figure("kube_play_s", play_s)
        _figure("kube_healthz_s", ready["healthz"] + play_s)
        _figure("kube_ready_s", ready["readyz"] + play_s)
        yield {"docs": by_kind, "container": ctr, "pod_spec": pod_spec, "path": path, "pod": pods[0],
               "name": name, "url": url, "ready_s": ready["readyz"] + play_s, "healthz_s": ready["healthz"] + play_s}
    finally:
        _podman("kube", "down", str(path), timeout=180, check=False)
        for vol in volumes:
            _podman("volume", "rm", vol, check=False)


class TestKube:
    def test_pod_as_declared(self, kube):
        env = dict(line.split("=", 1) for line in json.loads(
            _podman("inspect", "--format", "{{json .Config.Env}}", kube["name"]).stdout))
        limits = kube["container"]["resources"]["limits"]
        assert env["GANPLAN_WORKERS"] == str(int(limits["cpu"]))  # resourceFieldRef limits.cpu
        assert env["GANPLAN_CHECK_THREADS"] == str(int(limits["cpu"]))  # the same: never the node's core count
        assert env["NUMBA_NUM_THREADS"] == str(int(limits["cpu"]))  # and numba's pool likewise
        assert "GANPLAN_TOKEN" not in env or env["GANPLAN_TOKEN"] == ""  # optional Secret absent: auth off
        assert _podman("exec", kube["name"], "id", "-u").stdout.strip() == str(
            kube["pod_spec"]["securityContext"]["runAsUser"])
        assert _podman("exec", kube["name"], "touch", "/probe-ro", check=False).returncode != 0  # read-only root
        assert _podman("exec", kube["name"], "touch", "/tmp/probe-rw", check=False).returncode == 0
        with Client(kube["url"], timeout=10) as client:
            card = client.model()
        camera = json.loads(kube["docs"]["ConfigMap"]["data"]["camera.json"])
        assert card.installed_camera == camera  # the ConfigMap, mounted and read through GANPLAN_CAMERA
        lat = _plan_latencies(kube["url"], n=3)
        _figure("kube_plan_latency_s_median", float(np.median(lat)))

    def test_service_selects_the_pod(self, kube):
        """podman 4.3 accepts the Service and publishes nothing for it: check what it would route to."""
        svc = kube["docs"]["Service"]
        labels = json.loads(_podman("pod", "inspect", "--format", "{{json .Labels}}", kube["pod"]).stdout)
        assert svc["spec"]["selector"].items() <= labels.items(), (svc["spec"]["selector"], labels)
        names = {p.get("name") for p in kube["container"]["ports"]}
        assert all(p["targetPort"] in names or isinstance(p["targetPort"], int) for p in svc["spec"]["ports"])

    def test_startup_and_probe_timings(self, kube):
        c = kube["container"]
        startup, readiness, liveness = c["startupProbe"], c["readinessProbe"], c["livenessProbe"]
        budget = startup.get("initialDelaySeconds", 0) + startup["periodSeconds"] * startup["failureThreshold"]
        # a kubelet probing every periodSeconds sees the pod ready at most one period after it is
        kubelet_ready = kube["ready_s"] + startup["periodSeconds"]
        _figure("kube_startup_budget_s", budget)
        _figure("kube_startup_budget_used", kubelet_ready / budget)
        assert kubelet_ready < budget, f"ready after {kube['ready_s']:.1f} s, startup probe budget {budget} s"
        # podman runs the liveness probe from the start (no startup gate): its first check must pass
        assert kube["healthz_s"] < liveness.get("initialDelaySeconds", 0) + liveness["periodSeconds"]
        # the liveness probe as podman converted it, with the declared timings
        hc = json.loads(_podman("inspect", "--format", "{{json .Config.Healthcheck}}", kube["name"]).stdout)
        assert "ganplan-probe /healthz" in " ".join(hc["Test"]), hc
        assert hc["Interval"] == liveness["periodSeconds"] * 10**9
        assert hc["Timeout"] == liveness["timeoutSeconds"] * 10**9
        assert hc["Retries"] == liveness["failureThreshold"]
        # probes answer within their timeoutSeconds while every worker plans
        rgb, depth, start, goal = _frame()
        workers = int(c["resources"]["limits"]["cpu"])
        done: list = []

        def busy(seed: int) -> None:
            with Client(kube["url"], timeout=60, max_retries=0) as cl:
                done.append(cl.plan(rgb, depth, start, goal, planner="rrtstar", time=4.0, seed=seed).error_code)

        threads = [threading.Thread(target=busy, args=(s,), daemon=True) for s in range(workers)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while _get(kube["url"], "/readyz", 2.0)[2].get("in_flight", 0) < workers and time.monotonic() < deadline:
            time.sleep(0.05)
        live, ready, statuses = [], [], []
        for _ in range(10):
            code, sec, _ = _get(kube["url"], "/healthz", liveness["timeoutSeconds"])
            assert code == 200, "liveness probe failed while planning"
            live.append(sec)
            code, sec, _ = _get(kube["url"], "/readyz", readiness["timeoutSeconds"])
            assert code is not None, "readiness probe timed out while planning"
            ready.append(sec)
            statuses.append(code)
            time.sleep(0.2)
        hc_run = _podman("healthcheck", "run", kube["name"], check=False)
        for t in threads:
            t.join(timeout=60)
        assert hc_run.returncode == 0, f"podman's liveness check failed under load: {hc_run.stdout}{hc_run.stderr}"
        assert len(done) == workers and set(done) <= {MoveItErrorCode.SUCCESS, MoveItErrorCode.TIMED_OUT}, done
        _figure("kube_healthz_under_load_s_max", max(live))
        _figure("kube_readyz_under_load_s_max", max(ready))
        _figure("kube_readyz_under_load_200_share", statuses.count(200) / len(statuses))

    def test_graceful_stop_within_termination_grace(self, kube):
        """As a kubelet does: SIGTERM, terminationGracePeriodSeconds, then SIGKILL (podman stop -t).

        Not `podman kube down` directly: podman 4.3 ignores terminationGracePeriodSeconds (stop
        timeout 10 s) and stops the pod's infra container first, which cuts the in-flight
        response on the way out even when the service drains.
        """
        grace = float(kube["pod_spec"]["terminationGracePeriodSeconds"])
        stop = _stop_with_plan_in_flight(kube["url"], ["podman", "stop", "-t", str(int(grace)), kube["name"]])
        state = _state(kube["name"])
        _figure("kube_stop_s", stop["stop_s"])
        _figure("kube_stop_plan_answered_s", stop["answered_s"] or -1)
        _figure("kube_stop_unready_s", stop["unready_s"] or -1)
        _assert_drained(stop, grace)
        assert state["status"] == "exited" and state["exit"] == 0, f"{state} (137 = SIGKILL)"
        t0 = time.monotonic()
        _podman("kube", "down", str(kube["path"]), timeout=180)
        _figure("kube_down_s", time.monotonic() - t0)
        assert _podman("pod", "exists", kube["pod"], check=False).returncode != 0
