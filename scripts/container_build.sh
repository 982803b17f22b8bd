#!/usr/bin/env bash
# Build and run the GANPlan serving image with podman (the Dockerfile also builds with
# plain `docker build .`). Used by tests/test_container.py; a person can run it too:
#
#   scripts/container_build.sh base            # local base image via debootstrap (root; no registry needed)
#   scripts/container_build.sh build           # build the image (tag $GANPLAN_IMAGE)
#   scripts/container_build.sh run NAME PORT   # start it on 127.0.0.1:PORT, print the container id
#   scripts/container_build.sh rm NAME         # remove that container (only that one)
#   scripts/container_build.sh all             # base (if needed) + build + run + wait healthy
#   scripts/container_build.sh compose ARGS... # podman-compose ARGS with this podman setup
#   scripts/container_build.sh podman ARGS...  # podman ARGS with this podman setup (e.g. kube play)
#
# Environment:
#   GANPLAN_CONTAINER_WORK  podman storage/config and the base rootfs (default /tmp/ganplan-container)
#   GANPLAN_IMAGE           image tag (default localhost/ganplan:dev)
#   BASE_IMAGE              base image for the build; default: the local debootstrap base
#                           if it exists, else python:3.11-slim (needs a registry)
#   DEBIAN_MIRROR           mirror for debootstrap (default: the one apt already uses)
#   PODMAN_RUNTIME          OCI runtime (default runc; crun fails on some hosts)
#
# pip inside the build uses the host's pip configuration (index URLs, find-links, CA
# bundle), read with `pip config list` at build time and passed as build args; local
# index directories are mounted read-only. Nothing about the host is written to a file
# in the repository.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="${GANPLAN_CONTAINER_WORK:-/tmp/ganplan-container}"
IMAGE="${GANPLAN_IMAGE:-localhost/ganplan:dev}"
LOCAL_BASE="localhost/ganplan-base:bookworm"
RUNTIME="${PODMAN_RUNTIME:-runc}"
HOST_PYTHON="${HOST_PYTHON:-python3}"

log() { printf '[container_build] %s\n' "$*" >&2; }
die() { log "error: $*"; exit 1; }

setup_podman() {
    command -v podman >/dev/null || die "podman is not installed (apt-get install podman buildah runc)"
    mkdir -p "$WORK/storage" "$WORK/run"
    if [[ ! -f "$WORK/storage.conf" ]]; then
        cat >"$WORK/storage.conf" <<EOF
[storage]
driver = "overlay"
graphroot = "$WORK/storage"
runroot = "$WORK/run"
EOF
    fi
    if [[ ! -f "$WORK/containers.conf" ]]; then
        cat >"$WORK/containers.conf" <<EOF
[engine]
runtime = "$RUNTIME"
events_logger = "file"
cgroup_manager = "cgroupfs"
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]
EOF
    fi
    export CONTAINERS_STORAGE_CONF="$WORK/storage.conf"
    export CONTAINERS_CONF="$WORK/containers.conf"
}

podman_() { podman --runtime "$RUNTIME" "$@"; }

debian_mirror() {
    if [[ -n "${DEBIAN_MIRROR:-}" ]]; then echo "$DEBIAN_MIRROR"; return; fi
    local m=""
    if compgen -G "/etc/apt/sources.list.d/*.sources" >/dev/null; then
        m="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/*.sources)"
    fi
    if [[ -z "$m" && -f /etc/apt/sources.list ]]; then
        m="$(awk '/^deb / {for (i = 2; i <= NF; i++) if ($i ~ /^(https?|file):/) {print $i; exit}}' /etc/apt/sources.list)"
    fi
    [[ -n "$m" ]] || die "cannot find the apt mirror; set DEBIAN_MIRROR"
    echo "$m"
}

cmd_base() {
    setup_podman
    if podman_ image exists "$LOCAL_BASE"; then log "base $LOCAL_BASE exists"; return; fi
    command -v debootstrap >/dev/null || die "debootstrap is not installed"
    [[ "$(id -u)" == 0 ]] || die "debootstrap needs root"
    local dir="$WORK/rootfs" mirror
    mirror="$(debian_mirror)"
    rm -rf "$dir"
    log "debootstrap bookworm from the host's apt mirror into $dir"
    debootstrap --variant=minbase \
        --include=python3,python3-venv,python3-pip,ca-certificates,libgomp1 \
        bookworm "$dir" "$mirror" >"$WORK/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/debootstrap.log" >&2; die "debootstrap failed"; }
    # a smaller base: no apt caches, man pages, translations; docs but their copyright files
    rm -rf "$dir"/var/cache/apt/archives/*.deb "$dir"/var/lib/apt/lists/* \
        "$dir"/usr/share/man/* "$dir"/usr/share/locale/* "$dir"/usr/share/info/*
    find "$dir"/usr/share/doc -type f ! -name copyright -delete
    tar -C "$dir" -c . | podman_ import \
        --change 'CMD ["/bin/bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        - "$LOCAL_BASE" >/dev/null
    rm -rf "$dir"
    log "imported $LOCAL_BASE"
}

# Host pip configuration -> build args (+ read-only mounts for local index directories).
pip_build_args() {
    local key value
    local -A seen=()
    while IFS= read -r line; do
        key="${line%%=*}"; value="${line#*=}"
        value="${value#\'}"; value="${value%\'}"
        key="${key#*.}"            # global.index-url -> index-url
        [[ -n "${seen[$key]:-}" ]] && continue
        seen[$key]=1
        case "$key" in
            index-url) BUILD_ARGS+=(--build-arg "PIP_INDEX_URL=$value") ;;
            extra-index-url) BUILD_ARGS+=(--build-arg "PIP_EXTRA_INDEX_URL=$value") ;;
            find-links) BUILD_ARGS+=(--build-arg "PIP_FIND_LINKS=$value") ;;
            trusted-host) BUILD_ARGS+=(--build-arg "PIP_TRUSTED_HOST=$value") ;;
            cert) BUILD_ARGS+=(--build-arg "PIP_CERT=$value") ;;
            *) continue ;;
        esac
        for loc in $value; do
            loc="${loc#file://}"
            if [[ "$loc" == /* && -e "$loc" ]]; then
                # mount the index root (e.g. /opt/pypi for /opt/pypi/simple) read-only
                [[ "$(basename "$loc")" == simple ]] && loc="$(dirname "$loc")"
                BUILD_ARGS+=(-v "$loc:$loc:ro")
            fi
        done
    done < <("$HOST_PYTHON" -m pip config list 2>/dev/null | sort)
    local ca=/etc/ssl/certs/ca-certificates.crt
    if [[ -f "$ca" ]]; then BUILD_ARGS+=(-v "$ca:$ca:ro"); fi
}

cmd_build() {
    setup_podman
    local base="${BASE_IMAGE:-}"
    if [[ -z "$base" ]]; then
        if podman_ image exists "$LOCAL_BASE"; then base="$LOCAL_BASE"; else base="python:3.11-slim"; fi
    fi
    BUILD_ARGS=(--build-arg "BASE_IMAGE=$base")
    pip_build_args
    log "building $IMAGE from $base"
    local t0=$SECONDS
    podman_ build --format docker --pull=never --layers --network host -t "$IMAGE" "${BUILD_ARGS[@]}" -f "$ROOT/Dockerfile" "$ROOT" >&2
    log "built $IMAGE in $((SECONDS - t0)) s; size $(podman_ image inspect --format '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}')"
}

cmd_run() {
    setup_podman
    local name="${1:?name}" port="${2:-8000}"
    shift 2 || true
    podman_ run -d --name "$name" \
        --ulimit nofile=20000:20000 --ulimit nproc=32768:32768 \
        -p "127.0.0.1:$port:8000" "$@" "$IMAGE"
}

cmd_rm() {
    setup_podman
    local name="${1:?name}"
    podman_ rm -f -t 5 "$name" >/dev/null 2>&1 || true
}

# Wait until the container's /healthz and /readyz answer 200 on the host port.
cmd_wait() {
    local port="${1:-8000}" deadline=$((SECONDS + ${2:-120}))
    until "$HOST_PYTHON" - "$port" <<'EOF'
import sys, urllib.request
for path in ("/healthz", "/readyz"):
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}{path}", timeout=2)
    except Exception:
        sys.exit(1)
EOF
    do
        ((SECONDS < deadline)) || die "service on port $port not ready"
        sleep 1
    done
    log "ready on 127.0.0.1:$port"
}

cmd_all() {
    [[ -n "${BASE_IMAGE:-}" ]] || cmd_base
    cmd_build
    cmd_rm ganplan-dev
    cmd_run ganplan-dev "${1:-8000}"
    cmd_wait "${1:-8000}"
}

case "${1:-all}" in
    base) cmd_base ;;
    build) cmd_build ;;
    run) shift; cmd_run "$@" ;;
    rm) shift; cmd_rm "$@" ;;
    wait) shift; cmd_wait "$@" ;;
    size) setup_podman; podman_ image inspect --format '{{.Size}}' "$IMAGE" ;;
    all) shift || true; cmd_all "$@" ;;
    podman) shift; setup_podman; podman_ "$@" ;;
    compose) shift; setup_podman
        PODMAN_COMPOSE="${PODMAN_COMPOSE:-$(dirname "$HOST_PYTHON")/podman-compose}"
        [[ -x "$PODMAN_COMPOSE" ]] || PODMAN_COMPOSE="$(command -v podman-compose)" \
            || die "podman-compose is not installed (pip install -e '.[dev]')"
        exec "$PODMAN_COMPOSE" "$@" ;;
    *) die "usage: $0 base|build|run NAME PORT|rm NAME|wait PORT|size|all [PORT]|compose ARGS|podman ARGS" ;;
esac
