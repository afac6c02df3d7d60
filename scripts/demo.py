"""`make demo`: the render service end to end on this machine.

Starts `hairlook serve` on the embedded queue (SQLite in a fresh data folder, the embedded workers, the real
hairpt), submits examples/demo_job.json and a small wedge (a batch of 2 x 2 jobs: melanin x geometry mode) over
the HTTP API, shows each job's progress from GET /v1/jobs, prints where the outputs are (their URLs and the files
under the data folder) and keeps serving until Ctrl-C. With --exit it stops the service once every job has ended
and exits 0 when all succeeded, 1 otherwise.

    .venv/bin/python scripts/demo.py [--port 8000] [--data-dir out/demo-service] [--exit] [--timeout S]

A busy port falls back to a free one (said so on the terminal). The service's own log goes to
DATA_DIR/serve.log. One demo at a time per data folder (DATA_DIR.lock), since every run starts the folder afresh.
"""

from __future__ import annotations

import argparse
import copy
import errno
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from tqdm import tqdm

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PORT = 8000
DEFAULT_JOB = REPO_ROOT / "examples" / "demo_job.json"
FINAL = {"succeeded", "failed", "canceled"}
POLL_S = 0.25

# The wedge: the demo job, smaller and with fewer samples, over two melanin values x two geometry modes.
WEDGE_RENDER = {"width": 128, "height": 128, "spp": 8}
WEDGE_AXES = [{"path": "material.melanin", "values": [0.2, 0.8]},
              {"path": "geometry.mode", "values": ["dots", "lss_emulated"]}]


class DemoError(Exception):
    """A problem that ends the demo with one line (exit 1)."""


def say(msg: str) -> None:
    tqdm.write(f"demo: {msg}", file=sys.stdout)
    sys.stdout.flush()


def rel(path: Path) -> str:
    """A path as the user typed from the repository root where it lies inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


# ------------------------------------------------------------------------------------------------ the service
def port_is_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise
    return True


def any_free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def choose_port(host: str, wanted: int) -> int:
    if port_is_free(host, wanted):
        return wanted
    port = any_free_port(host)
    say(f"port {wanted} on {host} is busy (another program listens there); serving on port {port} instead "
        f"(DEMO_PORT=N chooses another)")
    return port


def lock_data_dir(data_dir: Path):
    """An exclusive lock on DATA_DIR.lock for the demo's lifetime (the folder is wiped at the start)."""
    data_dir.parent.mkdir(parents=True, exist_ok=True)
    lock_path = data_dir.with_name(data_dir.name + ".lock")
    f = open(lock_path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        other = f.read().strip() or "?"
        f.close()
        raise DemoError(f"another demo (pid {other}) is using {rel(data_dir)}; stop it first (Ctrl-C) or pass "
                        f"--data-dir") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


class Service:
    """`hairlook serve` in its own process group (a terminal's Ctrl-C reaches the demo, which stops it once)."""

    def __init__(self, data_dir: Path, host: str, port: int):
        self.data_dir, self.host, self.port = data_dir, host, port
        self.url = f"http://{host}:{port}"
        self.log_path = data_dir / "serve.log"
        self.proc: subprocess.Popen | None = None

    def log_tail(self, n: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""

    def start(self, timeout: float = 120.0) -> None:
        env = dict(os.environ)
        env["HAIRLOOK_DATA_DIR"] = str(self.data_dir)
        for k in ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_QUEUE"):   # the embedded queue: SQLite in the data folder,
            env.pop(k, None)                                   # rendered by the service's own workers
        env.setdefault("PYTHONUNBUFFERED", "1")
        args = [sys.executable, "-m", "hairlook", "serve", "--host", self.host, "--port", str(self.port)]
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(args, cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        with httpx.Client(base_url=self.url, timeout=5.0) as c:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise DemoError(f"hairlook serve exited with {self.proc.returncode} while starting; its log "
                                    f"({rel(self.log_path)}):\n{self.log_tail()}")
                try:
                    if c.get("/healthz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
        raise DemoError(f"hairlook serve did not answer {self.url}/healthz within {timeout:.0f} s; its log "
                        f"({rel(self.log_path)}):\n{self.log_tail()}")

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGINT (the service's clean shutdown: renders stop, their jobs go back to the queue); SIGKILL after
        ``timeout``. Returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                say(f"hairlook serve did not stop within {timeout:.0f} s of SIGINT; killing it")
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


# ------------------------------------------------------------------------------------------------ the jobs
def client_headers() -> dict[str, str]:
    """A bearer token when the service will want one (HAIRLOOK_API_TOKEN is set: the first token)."""
    tokens = [t.strip() for t in os.environ.get("HAIRLOOK_API_TOKEN", "").split(",") if t.strip()]
    return {"Authorization": f"Bearer {tokens[0]}"} if tokens else {}


def check(r: httpx.Response, what: str) -> dict:
    if r.status_code not in (200, 201):
        raise DemoError(f"{what}: HTTP {r.status_code}: {r.text[:2000]}")
    return r.json()


def submit_all(c: httpx.Client, job_path: Path) -> tuple[list[tuple[str, str]], dict]:
    """POST the job and the wedge; returns ([(job id, label)], the batch's answer)."""
    try:
        job = json.loads(job_path.read_text())
    except (OSError, ValueError) as e:
        raise DemoError(f"cannot read {job_path}: {e}") from None
    rec = check(c.post("/v1/jobs", json=job, params={"tag": ["demo"]}), f"POST /v1/jobs ({rel(job_path)})")
    jobs = [(rec["id"], job_path.stem)]
    base = copy.deepcopy(job)
    base.setdefault("render", {}).update(WEDGE_RENDER)
    batch = check(c.post("/v1/batches", json={"job": base, "wedge": WEDGE_AXES}), "POST /v1/batches (the wedge)")
    summary = check(c.get(f"/v1/batches/{batch['id']}"), "GET /v1/batches/ID")
    labels = {row["job_id"]: row["label"] for row in summary["jobs"]}
    jobs += [(i, f"wedge {labels.get(i, i[:8])}") for i in batch["job_ids"]]
    return jobs, batch


def fetch_jobs(c: httpx.Client, ids: set[str]) -> dict[str, dict]:
    """The demo's jobs from GET /v1/jobs (every page; the data folder is this demo's own)."""
    out: dict[str, dict] = {}
    cursor = None
    while True:
        params: dict = {"limit": 500, **({"cursor": cursor} if cursor else {})}
        page = check(c.get("/v1/jobs", params=params), "GET /v1/jobs")
        out.update({j["id"]: j for j in page["jobs"] if j["id"] in ids})
        cursor = page.get("next_cursor")
        if not cursor or len(out) == len(ids):
            return out


def watch(c: httpx.Client, jobs: list[tuple[str, str]], timeout: float | None) -> dict[str, dict]:
    """Progress until every job has ended: a bar per job on a terminal, a line per status change otherwise."""
    ids = {i for i, _ in jobs}
    width = max(len(label) for _, label in jobs)
    tty = sys.stdout.isatty()
    cols = shutil.get_terminal_size((100, 24)).columns
    bars = {}
    if tty:
        for pos, (i, label) in enumerate(jobs):
            bars[i] = tqdm(total=100, desc=label.ljust(width), position=pos, leave=True, file=sys.stdout,
                           bar_format="{desc} {bar} {n:3.0f}%{postfix}", ncols=cols if cols >= 60 else 100)
            bars[i].set_postfix_str("queued")
    seen: dict[str, str] = {}
    t0 = time.monotonic()
    try:
        while True:
            states = fetch_jobs(c, ids)
            for i, label in jobs:
                j = states.get(i)
                if j is None:
                    continue
                status, pct = j["status"], 100.0 * float(j.get("progress") or 0.0)
                if status == "succeeded":
                    pct = 100.0
                if tty and (bars[i].n != pct or seen.get(i) != status):
                    bar = bars[i]
                    bar.n = pct
                    bar.set_postfix_str(status if status != "failed" else f"failed: {j.get('error_kind')}",
                                        refresh=False)
                    bar.refresh()
                elif seen.get(i) != status:
                    extra = f" ({j.get('error_kind')}: {j.get('error')})" if status == "failed" else ""
                    say(f"{label}: {status}{extra} [{time.monotonic() - t0:.1f} s]")
                seen[i] = status
            if len(states) == len(ids) and all(j["status"] in FINAL for j in states.values()):
                return states
            if timeout is not None and time.monotonic() - t0 > timeout:
                pending = [label for i, label in jobs if states.get(i, {}).get("status") not in FINAL]
                raise DemoError(f"jobs still not done after {timeout:.0f} s: {', '.join(pending)}")
            time.sleep(POLL_S)
    finally:
        for bar in bars.values():
            bar.close()


def report(svc: Service, jobs: list[tuple[str, str]], states: dict[str, dict], batch: dict,
           c: httpx.Client, seconds: float) -> bool:
    ok = all(states[i]["status"] == "succeeded" for i, _ in jobs)
    counts: dict[str, int] = {}
    for j in states.values():
        counts[j["status"]] = counts.get(j["status"], 0) + 1
    say(f"{len(jobs)} jobs ended in {seconds:.1f} s: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    for i, label in jobs:
        j = states[i]
        if j["status"] != "succeeded":
            say(f"  {label}: {j['status']} ({j.get('error_kind')}: {j.get('error')})  {svc.url}/v1/jobs/{i}")
            continue
        folder = svc.data_dir / "outputs" / i / str(j["attempts"])
        if not folder.is_dir():                   # the attempt's folder, whatever its number
            found = sorted((svc.data_dir / "outputs" / i).glob("*"))
            folder = found[-1] if found else folder
        secs = (j.get("timings") or {}).get("seconds", {}).get("render")
        took = f", {secs:.1f} s" if isinstance(secs, int | float) else ""
        say(f"  {label} ({j['attempts']} attempt(s){took})")
        say(f"      {svc.url}/v1/jobs/{i}/outputs/render.png   (also " +
            ", ".join(n for n in j["outputs"] if n != "render.png") + ")")
        say(f"      files: {rel(folder)}/")
    summary = c.get(f"/v1/batches/{batch['id']}")
    sheet = summary.json().get("contact_sheet") if summary.status_code == 200 else None
    if sheet:
        say(f"  wedge contact sheet: {svc.url}{sheet}")
        say(f"      file: {rel(svc.data_dir / 'batches' / batch['id'] / 'contact_sheet.png')}")
    say(f"  all outputs under {rel(svc.data_dir / 'outputs')}/<job id>/<attempt>/; service log "
        f"{rel(svc.log_path)}")
    return ok


def print_addresses(svc: Service) -> None:
    say(f"open the artist page: {svc.url}/   (job form, wedges, turntables, live progress; the CI dashboard: "
        f"{svc.url}/dashboard)")
    say(f"API docs: {svc.url}/docs   jobs: {svc.url}/v1/jobs   health: {svc.url}/healthz")


# ------------------------------------------------------------------------------------------------ main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="the render service demo (make demo)")
    ap.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT,
                    help=f"port (default {DEFAULT_PORT}; a busy port falls back to a free one)")
    ap.add_argument("--data-dir", type=Path, default=REPO_ROOT / "out" / "demo-service",
                    help="the service's data folder, started afresh (default out/demo-service)")
    ap.add_argument("--job", type=Path, default=DEFAULT_JOB, help="the job to submit (default examples/demo_job.json)")
    ap.add_argument("--exit", action="store_true",
                    help="stop the service once every job has ended: exit 0 when all succeeded, else 1")
    ap.add_argument("--timeout", type=float, default=None, metavar="S",
                    help="with --exit: give up (exit 1) when the jobs have not ended after S seconds (default 1800)")
    args = ap.parse_args(argv)
    if not 0 < args.port < 65536:
        ap.error(f"--port {args.port}: a port in 1..65535 is required")
    if args.timeout is None and args.exit:
        args.timeout = 1800.0
    return args


def _terminated(signum, frame) -> None:
    raise KeyboardInterrupt   # SIGTERM ends the demo as Ctrl-C does: the service is stopped on the way out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    data_dir = args.data_dir.resolve()
    svc: Service | None = None
    lock = None
    signal.signal(signal.SIGTERM, _terminated)
    try:
        lock = lock_data_dir(data_dir)
        if data_dir.exists():
            shutil.rmtree(data_dir)
        data_dir.mkdir(parents=True)
        port = choose_port(args.host, args.port)
        svc = Service(data_dir, args.host, port)
        say(f"starting hairlook serve on {svc.url} (data {rel(data_dir)}, embedded queue: SQLite + the "
            f"embedded workers; log {rel(svc.log_path)})")
        t0 = time.monotonic()
        svc.start()
        with httpx.Client(base_url=svc.url, timeout=30.0, headers=client_headers()) as c:
            workers = check(c.get("/healthz"), "GET /healthz").get("workers")
            say(f"service up in {time.monotonic() - t0:.1f} s with {workers} worker(s)")
            if not workers:
                raise DemoError("the service has no render workers (HAIRLOOK_WORKERS=0, or no usable Vulkan "
                                "device: see `hairlook devices`), so no job would ever run")
            print_addresses(svc)
            t1 = time.monotonic()
            jobs, batch = submit_all(c, args.job)
            say(f"submitted {rel(args.job)} and a {len(jobs) - 1}-job wedge (" +
                " x ".join(f"{a['path']} {a['values']}" for a in WEDGE_AXES) +
                f", {WEDGE_RENDER['width']}x{WEDGE_RENDER['height']}, {WEDGE_RENDER['spp']} spp)")
            states = watch(c, jobs, args.timeout if args.exit else None)
            ok = report(svc, jobs, states, batch, c, time.monotonic() - t1)
        if args.exit:
            code = svc.stop()
            svc = None
            if code not in (0, None):
                say(f"hairlook serve exited with {code}")
                return 1
            say("service stopped" + ("" if ok else "; some jobs did not succeed"))
            return 0 if ok else 1
        print_addresses(svc)
        say("serving until Ctrl-C")
        code = svc.proc.wait()
        say(f"hairlook serve exited by itself with {code}; its log: {rel(svc.log_path)}")
        svc = None
        return 1
    except KeyboardInterrupt:
        if svc is not None:
            say("stopping the service")
            svc.stop()
            svc = None
        return 130
    except DemoError as e:
        say(str(e))
        return 1
    except httpx.HTTPError as e:
        say(f"the service did not answer: {e}" + (f"; its log:\n{svc.log_tail()}" if svc else ""))
        return 1
    finally:
        if svc is not None:
            svc.stop()
        if lock is not None:
            lock.close()


if __name__ == "__main__":
    sys.exit(main())
