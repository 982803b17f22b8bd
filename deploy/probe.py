#!/usr/bin/env python3
"""ganplan-probe [PATH]: exit 0 when http://127.0.0.1:$GANPLAN_PORT/PATH answers 2xx, 1 otherwise.

Installed in the image as /usr/local/bin/ganplan-probe; the image's HEALTHCHECK (/healthz),
compose's healthcheck (/readyz) and the Kubernetes liveness probe (exec, /healthz) run it.
One word per argument on purpose: podman kube play joins an exec probe's command with spaces
into a shell command line (an argument with spaces in it breaks), and it turns an httpGet
probe into curl, which the image does not have. PATH defaults to /healthz; the timeout is
$GANPLAN_PROBE_TIMEOUT seconds (default 2).
"""

import os
import sys
import urllib.request


def main(argv: list[str]) -> int:
    path = argv[1] if len(argv) > 1 else "/healthz"
    url = "http://127.0.0.1:%s/%s" % (os.environ.get("GANPLAN_PORT", "8000"), path.lstrip("/"))
    try:
        with urllib.request.urlopen(url, timeout=float(os.environ.get("GANPLAN_PROBE_TIMEOUT", "2"))) as r:
            return 0 if 200 <= r.status < 300 else 1
    except Exception as exc:  # noqa: BLE001 - any failure is "not healthy"; say why on stderr
        print(f"ganplan-probe: {url}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
