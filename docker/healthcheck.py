"""The images' HEALTHCHECK (exit 0: healthy, 1: unhealthy; one line on stdout says why).

    python healthcheck.py api [URL]      # GET URL (default http://127.0.0.1:8000/healthz) answers 200
    python healthcheck.py worker [HOST]  # the `hairlook worker` of this container (HOST, default its
                                         # hostname) answers a Celery ping

The worker check sends a Celery ping through the broker (HAIRLOOK_BROKER_URL, as the worker reads it) to the
worker nodes of this host: `hairlook worker` names its node hairlook-<device>-<pid>@<hostname>,
and a container's hostname is its own, so the glob ``*@<hostname>`` matches exactly this container's worker
whatever its pid. The reply comes from the worker's main process, which keeps consuming its broker connection
while the prefork child renders, so a busy worker is healthy; a worker that hangs, lost the broker or
exited is not. It does not ask the API: an API outage must not mark every worker unhealthy (the workers
retry the API on their own, and the API lists them with their last heartbeat under /v1/workers).
"""

from __future__ import annotations

import importlib.util
import socket
import sys
import urllib.error
import urllib.request
from pathlib import Path

API_URL = "http://127.0.0.1:8000/healthz"
PING_TIMEOUT_S = 5.0


def check_api(url: str = API_URL) -> tuple[bool, str]:
    try:
        with urllib.request.urlopen(url, timeout=PING_TIMEOUT_S) as r:
            body = r.read(400).decode("utf-8", "replace")
            return r.status == 200, f"{url}: {r.status} {body}"
    except urllib.error.HTTPError as e:
        return False, f"{url}: {e.code} {e.read(400).decode('utf-8', 'replace')}"
    except (OSError, ValueError) as e:
        return False, f"{url}: {type(e).__name__}: {e}"


def _distributed_module():
    """hairlook.worker.distributed, the worker's own Celery configuration (its broker transport options must
    match: the Redis binding tables use its key separator), loaded from its file: importing it as
    ``hairlook.worker.distributed`` runs the package's __init__, which loads the renderer and the store
    (seconds of CPU, next to a render that keeps every core busy). The module imports only celery and
    hairlook.config."""
    import hairlook.config

    path = Path(hairlook.config.__file__).with_name("worker") / "distributed.py"
    spec = importlib.util.spec_from_file_location("hairlook_healthcheck_distributed", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def check_worker(hostname: str | None = None) -> tuple[bool, str]:
    from hairlook.config import Settings

    app = _distributed_module().make_celery(Settings())
    pattern = f"*@{hostname or socket.gethostname()}"
    try:
        with app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=PING_TIMEOUT_S)
            # limit=1: one worker per container, so the first reply ends the wait
            replies = app.control.ping(timeout=PING_TIMEOUT_S, pattern=pattern, matcher="glob", limit=1,
                                       connection=conn)
    except Exception as e:  # the broker does not answer
        return False, f"ping {pattern}: {type(e).__name__}: {e}"
    finally:
        app.close()
    nodes = sorted(name for reply in replies for name in reply)
    if not nodes:
        return False, f"ping {pattern}: no worker answered within {PING_TIMEOUT_S:g} s"
    return True, f"ping {pattern}: {', '.join(nodes)}"


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("api", "worker"):
        print("usage: healthcheck.py api [URL] | worker", file=sys.stderr)
        return 2
    ok, why = check_api(*argv[1:2]) if argv[0] == "api" else check_worker(*argv[1:2])
    print(("healthy: " if ok else "unhealthy: ") + why)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
