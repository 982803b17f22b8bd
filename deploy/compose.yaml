# GANPlan next to a robot controller.  From the repository root:
#   docker compose -f deploy/compose.yaml up --build
#   podman: scripts/container_build.sh build, then
#   GANPLAN_IMAGE=localhost/ganplan:dev scripts/container_build.sh compose -f deploy/compose.yaml up -d
# The controller polls the planner's /readyz before it plans (deploy/controller.py).
# tests/test_container.py runs this file with podman-compose (deploy/README.md says what podman does with it).
name: ganplan

services:
  planner:
    build:
      context: ..
      dockerfile: Dockerfile
    image: ${GANPLAN_IMAGE:-ganplan:latest}
    environment:
      GANPLAN_HOST: 0.0.0.0
      GANPLAN_PORT: "8000"
      GANPLAN_TOKEN: ${GANPLAN_TOKEN:-}        # empty = auth off
      GANPLAN_WORKERS: ${GANPLAN_WORKERS:-2}   # planning processes (one per core)
      GANPLAN_LOG_LEVEL: info
      # The installed camera: this cell's calibration (K, size, optical-frame pose in the base
      # frame), used for every request that has no `camera`. deploy/camera.json holds the
      # training camera's values as an EXAMPLE: replace them with your calibration. Inline JSON
      # works too, e.g. GANPLAN_CAMERA: '{"width": 640, "height": 480, "k": [...], "pose": {...}}'.
      # Unset, requests without `camera` are answered 422; a bad value stops start-up.
      GANPLAN_CAMERA: /etc/ganplan/camera.json
    volumes:
      - ./camera.json:/etc/ganplan/camera.json:ro
    ports:
      - "127.0.0.1:${GANPLAN_HOST_PORT:-8000}:8000"   # loopback only; the controller uses the compose network
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop: [ALL]
    ulimits:
      nofile: { soft: 20000, hard: 20000 }
      nproc: { soft: 32768, hard: 32768 }
    cpus: 2
    mem_limit: 3g                               # ~0.95 GB a planning worker after warm-up (collision grids), 2 workers
    healthcheck:                               # ready = model loaded and warmed
      test: ["CMD", "ganplan-probe", "/readyz"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 60s
    restart: unless-stopped
    # SIGTERM drains in-flight work: ganplan serve waits request_timeout + body_timeout + 1 s
    # (26 s with the defaults) before it stops; compose's default (10 s) would SIGKILL it first.
    stop_signal: SIGTERM
    stop_grace_period: 30s

  controller:
    image: ${GANPLAN_IMAGE:-ganplan:latest}     # the serving image ships ganplan_client too
    command: ["python3", "/deploy/controller.py"]
    # docker compose starts it once the planner's healthcheck passes; podman-compose skips that
    # condition on podman < 4.6 and podman runs no healthchecks without systemd, so the
    # controller waits for /readyz itself as well.
    depends_on:
      planner:
        condition: service_healthy
    environment:
      GANPLAN_URL: http://planner:8000
      GANPLAN_TOKEN: ${GANPLAN_TOKEN:-}
      GANPLAN_TIMEOUT: "10"
      GANPLAN_FRAME: /examples/sample_frame.npz
      CONTROLLER_PERIOD: ${CONTROLLER_PERIOD:-2}
      CONTROLLER_ITERATIONS: ${CONTROLLER_ITERATIONS:-0}   # 0 = forever; N = plan N times, exit 0 if all succeeded
      CONTROLLER_EXECUTE_MAX: ${CONTROLLER_EXECUTE_MAX:-5}
      CONTROLLER_PLANNING_TIME: ${CONTROLLER_PLANNING_TIME:-1}
      CONTROLLER_READY_TIMEOUT: "300"          # it polls /readyz itself (see depends_on above)
    volumes:
      - ./controller.py:/deploy/controller.py:ro
      - ../examples:/examples:ro
    read_only: true
    healthcheck:
      disable: true
    restart: on-failure                        # a bounded run (CONTROLLER_ITERATIONS) that succeeded stays done
    stop_grace_period: 5s                      # it stops on SIGTERM between two steps
