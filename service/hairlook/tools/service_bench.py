"""Benchmarks of the render service (numbers, not pass/fail): `hairlook bench service`.

Three measurements, each against a real `hairlook serve` that this tool starts as a subprocess on a free port with
its own temporary data folder (SQLite store), talking to it over HTTP only:

* queue overhead: one small job rendered ``runs`` times directly (``render_job``, what `hairlook render` does) and
  submitted to `hairlook serve --workers 1`, timed from the POST to the client seeing ``succeeded`` (polling
  GET /v1/jobs/{id} every ``poll_ms``). Direct and service runs alternate (one warm-up of each first), so drift of
  a shared machine hits both alike. overhead = median(service) - median(direct); its bounds are the smallest and
  largest difference of a direct run and the service run after it. The service's own timestamps split a service
  run into queue wait (created -> started), render (render_job's wall time in the worker) and the rest.
* API latency: `hairlook serve --workers 0` (jobs stay queued), ``queued`` jobs submitted by ``clients``
  concurrent clients (submit latency), then every client issues ``requests`` requests to each of GET /v1/jobs/{id}
  (a random queued job), GET /v1/jobs?limit=50 and GET /healthz, in random order. Latency per request is from
  sending it to having read the whole response, in the client (httpx AsyncClient, one connection per client).
* read throughput (``--only reads``, not part of the default run; needs ``wrk``): `hairlook serve --workers 0`
  with ``queued`` jobs, and a bare FastAPI app with one async JSON route (hairlook.tools.bare_app) under the
  same uvicorn, side by side; ``wrk -t1 -c<connections> -d<seconds>`` on the bare route, /healthz, GET
  /v1/jobs/{id} and GET /v1/jobs?limit=50, ``rounds`` times in turn. Requests/s and p99 latency per route
  (medians over the rounds), and each route's requests/s as a ratio to the bare route's of the same round.
* first preview (``--only preview``, not part of the default run): one job (default examples/demo_job.json, always
  rendered) submitted ``runs`` times to two `hairlook serve --workers 1` side by side, one publishing progressive
  previews and one not (HAIRLOOK_PROGRESS_PREVIEWS=0), runs alternated, both workers warm (their renderer warmed
  up, one job each first that is not kept). Each run follows the job's events stream from right after the POST;
  the clock starts at the claim (the job's ``started_at``): to the first ``preview`` event the client receives (and
  to its ``published_at``, when the worker wrote it), and to the final image (``finished_at``; the client's
  ``succeeded`` event); ``first_batch_ms`` is the renderer's own time for its first batch (metrics.json), which no
  preview can come before. Without previews the first image a client gets is the final one: that is "before".

Results are Bencher Metric Format (BMF) JSON, as in bench.py:
    {"<benchmark>": {"<measure>": {"value": x, "lower_value": lo, "upper_value": hi}}}
Timings are wall clock, milliseconds. Latency measures: value = the percentile, bounds = the fastest and slowest
request of that route.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # loaded where used: the CLI builds this parser for every command
    import httpx

from hairlook.renderer import render_job

OVERHEAD_GOAL_MS = 100.0
READ_P99_GOAL_MS = 50.0
READ_ROUTES = ("get_job", "list_jobs", "healthz")
START_TIMEOUT_S = 60.0
JOB_TIMEOUT_S = 120.0
FIRST_PREVIEW_GOAL_MS = 1000.0
# Requests/s of a read route as a share of the bare FastAPI route's, and its p99 at `connections` (the goals).
READ_RATIO_GOALS = {"healthz": 0.7, "get_job": 0.4, "list_jobs": 0.15}
READ_P99_GOALS_MS = {"get_job": 50.0}
# The service's environment that would point it somewhere other than its own temporary data folder.
_SERVICE_ENV = ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_API_TOKEN", "HAIRLOOK_WORKERS", "HAIRLOOK_ASSET_ROOTS",
                "HAIRLOOK_BROKER_URL", "HAIRLOOK_PROGRESS_PREVIEWS", "HAIRLOOK_QUEUE")
DEMO_JOB = Path(__file__).resolve().parents[3] / "examples" / "demo_job.json"


def small_job(width: int = 32, height: int = 32, spp: int = 2) -> dict[str, Any]:
    """A job that renders in a fraction of a second on lavapipe: 300 wavy strands x 8 segments on a sphere."""
    return {
        "scene": {
            "grooms": [{"source": "builtin:wavy?strands=300&segments=8&seed=3",
                        "material": {"model": "far_field", "melanin": 0.4}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0}],
            "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
        },
        "geometry": {"mode": "lss_emulated"},
        "render": {"width": width, "height": height, "spp": spp, "max_bounces": 2, "max_opaque_bounces": 1,
                   "seed": 1, "reuse": False},   # every run renders (the service would answer a repeat at once)
    }


# ------------------------------------------------------------------------------------------------ the service
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """`hairlook serve` in a subprocess: its data in ``data_dir``, its log in ``data_dir/../serve.log``."""

    def __init__(self, data_dir: Path, workers: int, env: dict[str, str] | None = None):
        self.data_dir, self.workers = data_dir, workers
        self.extra_env = dict(env or {})
        self.log_path = data_dir.parent / f"{data_dir.name}-serve.log"
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log_tail(self, n: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""

    def __enter__(self) -> Service:
        env = {k: v for k, v in os.environ.items() if k not in _SERVICE_ENV}
        env["HAIRLOOK_DATA_DIR"] = str(self.data_dir)
        env.update(self.extra_env)
        self.port = _free_port()
        cmd = [sys.executable, "-m", "hairlook", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--workers", str(self.workers)]
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        import httpx

        deadline = time.monotonic() + START_TIMEOUT_S
        with httpx.Client(base_url=self.url, timeout=5.0) as c:
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"hairlook serve exited with {self.proc.returncode}:\n{self.log_tail()}")
                try:
                    if c.get("/healthz").status_code == 200:
                        return self
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    self.__exit__()
                    raise RuntimeError(f"hairlook serve did not answer in {START_TIMEOUT_S:.0f} s:\n{self.log_tail()}")
                time.sleep(0.1)

    def __exit__(self, *exc) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# ------------------------------------------------------------------------------------------------ statistics
def _stats(values: list[float]) -> dict[str, float]:
    return {"value": statistics.median(values), "lower_value": min(values), "upper_value": max(values)}


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0-100), linear between the closest ranks."""
    xs = sorted(values)
    if len(xs) == 1:
        return xs[0]
    k = (len(xs) - 1) * q / 100.0
    lo = math.floor(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _latency(values_ms: list[float]) -> dict[str, dict[str, float]]:
    lo, hi = min(values_ms), max(values_ms)
    return {"p50_ms": {"value": percentile(values_ms, 50), "lower_value": lo, "upper_value": hi},
            "p99_ms": {"value": percentile(values_ms, 99), "lower_value": lo, "upper_value": hi},
            "requests": {"value": float(len(values_ms)), "lower_value": float(len(values_ms)),
                         "upper_value": float(len(values_ms))}}


def _iso(text: str | None) -> float | None:
    return datetime.fromisoformat(text).timestamp() if text else None


# ------------------------------------------------------------------------------------------------ (a) overhead
def _service_run(c: httpx.Client, job: dict, poll_s: float) -> dict[str, float]:
    t0 = time.perf_counter()
    r = c.post("/v1/jobs", json=job)
    if r.status_code != 201:
        raise RuntimeError(f"POST /v1/jobs: {r.status_code} {r.text[:500]}")
    job_id = r.json()["id"]
    deadline = t0 + JOB_TIMEOUT_S
    while True:
        j = c.get(f"/v1/jobs/{job_id}").json()
        if j["status"] == "succeeded":
            total = time.perf_counter() - t0
            break
        if j["status"] in ("failed", "canceled"):
            raise RuntimeError(f"job {job_id} {j['status']}: {j.get('error')}")
        if time.perf_counter() > deadline:
            raise RuntimeError(f"job {job_id} still {j['status']} after {JOB_TIMEOUT_S:.0f} s")
        time.sleep(poll_s)
    created, started, finished = (_iso(j.get(k)) for k in ("created_at", "started_at", "finished_at"))
    render_s = ((j.get("timings") or {}).get("seconds") or {}).get("total")
    out = {"service_ms": total * 1e3}
    if created is not None and started is not None and finished is not None:
        out["queue_wait_ms"] = (started - created) * 1e3
        out["in_worker_ms"] = (finished - started) * 1e3
        if render_s is not None:
            out["worker_render_ms"] = render_s * 1e3
            out["worker_other_ms"] = (finished - started - render_s) * 1e3
        out["client_other_ms"] = total * 1e3 - (finished - created) * 1e3
    return out


def run_overhead(runs: int, work: Path, poll_ms: float = 10.0, job: dict | None = None) -> dict[str, Any]:
    import httpx

    job = job or small_job()
    job = {**job, "render": {**job.get("render", {}), "reuse": False}}   # a given job is timed too: rendered
    job_path = work / "job.json"
    job_path.write_text(json.dumps(job))
    direct: list[float] = []
    service: list[dict[str, float]] = []
    with Service(work / "svc-overhead", workers=1) as svc, httpx.Client(base_url=svc.url, timeout=30.0) as c:
        for i in range(runs + 1):   # run 0 warms both up (driver caches, imports) and is not kept
            t0 = time.perf_counter()
            render_job(job, work / "direct", job_path=job_path)
            d_ms = (time.perf_counter() - t0) * 1e3
            s = _service_run(c, job, poll_ms / 1e3)
            if i:
                direct.append(d_ms)
                service.append(s)
    service_ms = [s["service_ms"] for s in service]
    diffs = [s - d for s, d in zip(service_ms, direct, strict=True)]
    overhead = statistics.median(service_ms) - statistics.median(direct)
    bmf: dict[str, dict] = {
        "direct_ms": _stats(direct), "service_ms": _stats(service_ms),
        "overhead_ms": {"value": overhead, "lower_value": min(min(diffs), overhead),
                        "upper_value": max(max(diffs), overhead)},
    }
    for key in ("queue_wait_ms", "in_worker_ms", "worker_render_ms", "worker_other_ms", "client_other_ms"):
        values = [s[key] for s in service if key in s]
        if len(values) == len(service):
            bmf[key] = _stats(values)
    return {"runs": runs, "poll_ms": poll_ms, "job": job, "bmf": bmf, "goal_ms": OVERHEAD_GOAL_MS,
            "goal_met": overhead <= OVERHEAD_GOAL_MS}


# ------------------------------------------------------------------------------------------------ (b) latency
async def _timed(client: httpx.AsyncClient, method: str, url: str, **kw) -> tuple[float, httpx.Response]:
    t0 = time.perf_counter()
    r = await client.request(method, url, **kw)
    await r.aread()
    return (time.perf_counter() - t0) * 1e3, r


async def _latency_async(base_url: str, queued: int, clients: int, requests: int, job: dict,
                         seed: int) -> dict[str, list[float]]:
    import httpx

    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    pool = [httpx.AsyncClient(base_url=base_url, timeout=60.0, limits=limits) for _ in range(clients)]
    samples: dict[str, list[float]] = {"submit": [], **{r: [] for r in READ_ROUTES}}
    ids: list[str] = []
    errors: list[str] = []
    try:
        todo = iter(range(queued))

        async def submitter(c: httpx.AsyncClient) -> None:
            for _ in todo:   # one shared iterator: the clients take the submissions between them
                ms, r = await _timed(c, "POST", "/v1/jobs", json=job)
                if r.status_code != 201:
                    errors.append(f"POST /v1/jobs: {r.status_code} {r.text[:200]}")
                    return
                samples["submit"].append(ms)
                ids.append(r.json()["id"])

        await asyncio.gather(*(submitter(c) for c in pool))
        if errors:
            raise RuntimeError(errors[0])

        async def reader(c: httpx.AsyncClient, rng: random.Random) -> None:
            plan = [route for route in READ_ROUTES for _ in range(requests)]
            rng.shuffle(plan)
            for route in plan:
                if route == "get_job":
                    ms, r = await _timed(c, "GET", f"/v1/jobs/{rng.choice(ids)}")
                elif route == "list_jobs":
                    ms, r = await _timed(c, "GET", "/v1/jobs", params={"limit": 50})
                else:
                    ms, r = await _timed(c, "GET", "/healthz")
                if r.status_code != 200:
                    errors.append(f"{route}: {r.status_code} {r.text[:200]}")
                    return
                samples[route].append(ms)

        t0 = time.perf_counter()
        await asyncio.gather(*(reader(c, random.Random(seed + i)) for i, c in enumerate(pool)))
        samples["_read_wall_s"] = [time.perf_counter() - t0]
        if errors:
            raise RuntimeError(errors[0])
    finally:
        await asyncio.gather(*(c.aclose() for c in pool))
    return samples


def run_latency(queued: int, clients: int, requests: int, work: Path, job: dict | None = None,
                seed: int = 1) -> dict[str, Any]:
    job = job or small_job()
    with Service(work / "svc-latency", workers=0) as svc:
        samples = asyncio.run(_latency_async(svc.url, queued, clients, requests, job, seed))
    wall = samples.pop("_read_wall_s")[0]
    reads = sum(len(samples[r]) for r in READ_ROUTES)
    bmf = {route: _latency(values) for route, values in samples.items()}
    p99 = {route: bmf[route]["p99_ms"]["value"] for route in READ_ROUTES}
    return {"queued": queued, "clients": clients, "requests_per_route_per_client": requests,
            "read_throughput_rps": reads / wall if wall > 0 else math.nan, "bmf": bmf,
            "goal_ms": READ_P99_GOAL_MS, "goal_met": all(v <= READ_P99_GOAL_MS for v in p99.values())}


# ------------------------------------------------------------------------------------------------ (c) first preview
def _wait_workers(c: httpx.Client, n: int, svc: Service) -> None:
    """Until ``n`` embedded workers have registered (each warms its renderer up first)."""
    deadline = time.monotonic() + START_TIMEOUT_S * 5
    while sum(1 for w in c.get("/v1/workers").json()["workers"] if w.get("embedded")) < n:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the service's worker did not register:\n{svc.log_tail()}")
        time.sleep(0.1)


def _preview_run(c: httpx.Client, job: dict) -> dict[str, float]:
    """One job through the service, its events stream followed from right after the POST."""
    r = c.post("/v1/jobs", json=job)
    if r.status_code != 201:
        raise RuntimeError(f"POST /v1/jobs: {r.status_code} {r.text[:500]}")
    job_id = r.json()["id"]
    first: dict[str, Any] | None = None
    t_first = t_done = None
    previews = 0
    name = None
    with c.stream("GET", f"/v1/jobs/{job_id}/events", timeout=JOB_TIMEOUT_S) as ev:
        for line in ev.iter_lines():
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data = json.loads(line[5:])
                if name == "preview":
                    previews += 1
                    if first is None:
                        first, t_first = data, time.time()
                elif name == "status" and data.get("status") in ("succeeded", "failed", "canceled"):
                    t_done = time.time()
                    if data["status"] != "succeeded":
                        raise RuntimeError(f"job {job_id} {data['status']}: {data.get('error')}")
    j = c.get(f"/v1/jobs/{job_id}").json()
    started, finished = _iso(j.get("started_at")), _iso(j.get("finished_at"))
    if started is None or finished is None or t_done is None:
        raise RuntimeError(f"job {job_id}: no claim or finish time: {j}")
    out = {"claim_to_final_ms": (finished - started) * 1e3, "claim_to_client_final_ms": (t_done - started) * 1e3,
           "previews": float(previews)}
    batches = (c.get(f"/v1/jobs/{job_id}/outputs/metrics.json").json().get("timings_ms") or {}).get(
        "path_tracing_batches") or []
    if batches:   # the renderer's own time for the first batch: the least a first preview can wait
        out["first_batch_ms"] = float(batches[0])
    if first is not None and t_first is not None:
        out["claim_to_first_preview_ms"] = (t_first - started) * 1e3
        out["first_preview_spp"] = float(first["spp"])
        if first.get("published_at") is not None:
            out["claim_to_first_published_ms"] = (float(first["published_at"]) - started) * 1e3
    return out


def run_first_preview(runs: int, work: Path, job: dict | None = None) -> dict[str, Any]:
    """Time from the claim to the first preview (previews on) and to the final image (on and off), medians."""
    import httpx

    if job is None:
        if not DEMO_JOB.is_file():
            raise RuntimeError(f"{DEMO_JOB} is not there: give the job (--job PATH)")
        job = json.loads(DEMO_JOB.read_text())
    job = {**job, "render": {**job.get("render", {}), "reuse": False}}   # every run renders
    kept: dict[str, list[dict[str, float]]] = {"on": [], "off": []}
    with (Service(work / "svc-previews-on", workers=1, env={"HAIRLOOK_PROGRESS_PREVIEWS": "1"}) as on,
          Service(work / "svc-previews-off", workers=1, env={"HAIRLOOK_PROGRESS_PREVIEWS": "0"}) as off,
          httpx.Client(base_url=on.url, timeout=30.0) as c_on, httpx.Client(base_url=off.url, timeout=30.0) as c_off):
        _wait_workers(c_on, 1, on)
        _wait_workers(c_off, 1, off)
        for i in range(runs + 1):   # run 0 warms both up (prepare cache, scene cache) and is not kept
            for key, c in (("on", c_on), ("off", c_off)) if i % 2 == 0 else (("off", c_off), ("on", c_on)):
                res = _preview_run(c, job)
                if i:
                    kept[key].append(res)
    if not all("claim_to_first_preview_ms" in r for r in kept["on"]):
        raise RuntimeError("a run with previews on got no preview (is the job's first batch its last?): "
                           f"{kept['on']}")
    bmf: dict[str, dict[str, dict[str, float]]] = {}
    for key, results in kept.items():
        bmf[f"previews_{key}"] = {m: _stats([r[m] for r in results]) for m in results[0]
                                  if all(m in r for r in results)}
    first = bmf["previews_on"]["claim_to_first_preview_ms"]["value"]
    before = bmf["previews_off"]["claim_to_final_ms"]["value"]
    return {"runs": runs, "job": job, "bmf": bmf, "goal_ms": FIRST_PREVIEW_GOAL_MS,
            "goal_met": first <= FIRST_PREVIEW_GOAL_MS, "first_image_before_ms": before,
            "first_image_after_ms": first}


# ------------------------------------------------------------------------------------------------ both
def _wrk(url: str, connections: int, seconds: float) -> dict[str, float]:
    """wrk's requests/s and latency percentiles (ms) for ``url``."""
    import re
    import shutil

    exe = shutil.which("wrk")
    if exe is None:
        raise RuntimeError("wrk is not installed (Debian: apt-get install wrk; scripts/setup_system.sh does)")
    out = subprocess.run([exe, "-t1", f"-c{connections}", f"-d{seconds:g}s", "--latency", url], capture_output=True,
                         text=True, timeout=seconds + 60, check=True).stdout
    units = {"us": 1e-3, "ms": 1.0, "s": 1e3}

    def pct(p: str) -> float:
        m = re.search(rf"^\s*{p}%\s+([0-9.]+)(us|ms|s)\s*$", out, re.M)
        return float(m.group(1)) * units[m.group(2)] if m else math.nan

    m = re.search(r"Requests/sec:\s+([0-9.]+)", out)
    errors = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    return {"rps": float(m.group(1)) if m else 0.0, "p50_ms": pct("50"), "p99_ms": pct("99"),
            "non_2xx": float(errors.group(1)) if errors else 0.0}


class _Bare:
    """The bare FastAPI app under uvicorn in a subprocess (as `hairlook serve` runs uvicorn: log level info)."""

    def __init__(self, log_path: Path):
        self.log_path, self.port, self.proc = log_path, _free_port(), None

    def __enter__(self) -> _Bare:
        import httpx

        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "hairlook.tools.bare_app:app", "--host",
                                          "127.0.0.1", "--port", str(self.port), "--log-level", "info"],
                                         stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{self.port}/ping", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"the bare app did not start: {self.log_path.read_text(errors='replace')[-2000:]}")
            time.sleep(0.1)

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def run_reads(work: Path, queued: int = 200, connections: int = 50, seconds: float = 10.0, rounds: int = 3,
              job: dict | None = None) -> dict[str, Any]:
    import httpx

    job = job or small_job()
    with Service(work / "reads", workers=0) as svc, _Bare(work / "bare.log") as bare:
        with httpx.Client(base_url=svc.url, timeout=30.0) as c:
            ids = []
            for _ in range(queued):
                r = c.post("/v1/jobs", json=job)
                r.raise_for_status()
                ids.append(r.json()["id"])
        urls = {"bare": f"http://127.0.0.1:{bare.port}/ping", "healthz": f"{svc.url}/healthz",
                "get_job": f"{svc.url}/v1/jobs/{ids[len(ids) // 2]}", "list_jobs": f"{svc.url}/v1/jobs?limit=50"}
        per: dict[str, list[dict[str, float]]] = {k: [] for k in urls}
        ratios: dict[str, list[float]] = {k: [] for k in urls if k != "bare"}
        for _ in range(rounds):
            got = {k: _wrk(u, connections, seconds) for k, u in urls.items()}
            for k, v in got.items():
                per[k].append(v)
                if k != "bare":
                    ratios[k].append(v["rps"] / got["bare"]["rps"] if got["bare"]["rps"] else math.nan)
    bmf: dict[str, Any] = {}
    summary: dict[str, Any] = {}
    for k, runs in per.items():
        rps, p99 = [r["rps"] for r in runs], [r["p99_ms"] for r in runs]
        bmf[k] = {"requests_per_s": _stats(rps), "p99_ms": _stats(p99)}
        summary[k] = {"rps": statistics.median(rps), "p99_ms": statistics.median(p99),
                      "non_2xx": sum(r["non_2xx"] for r in runs)}
        if k in ratios:
            bmf[k]["ratio_to_bare"] = _stats(ratios[k])
            summary[k]["ratio"] = statistics.median(ratios[k])
    goals = {k: summary[k]["ratio"] >= g for k, g in READ_RATIO_GOALS.items()}
    goals.update({f"{k}_p99": summary[k]["p99_ms"] <= g for k, g in READ_P99_GOALS_MS.items()})
    return {"bmf": bmf, "summary": summary, "goals": goals, "connections": connections, "seconds": seconds,
            "rounds": rounds, "queued": queued}


def run_service_bench(runs: int = 10, queued: int = 200, clients: int = 50, requests: int = 20,
                      poll_ms: float = 10.0, overhead: bool = True, latency: bool = True,
                      work: Path | None = None, preview: bool = False,
                      preview_job: dict | None = None, reads: bool = False, connections: int = 50,
                      seconds: float = 10.0, rounds: int = 3) -> dict[str, Any]:
    tmp = tempfile.TemporaryDirectory(prefix="hairlook-service-bench-") if work is None else None
    work = Path(tmp.name) if tmp else Path(work)
    work.mkdir(parents=True, exist_ok=True)
    try:
        res: dict[str, Any] = {"bmf": {}}
        if overhead:
            res["overhead"] = run_overhead(runs, work, poll_ms)
            res["bmf"]["service/queue_overhead"] = res["overhead"]["bmf"]
        if latency:
            res["latency"] = run_latency(queued, clients, requests, work)
            for route, m in res["latency"]["bmf"].items():
                res["bmf"][f"service/latency/{route}"] = m
            res["bmf"]["service/latency/reads"] = {"throughput_rps": {
                "value": res["latency"]["read_throughput_rps"], "lower_value": res["latency"]["read_throughput_rps"],
                "upper_value": res["latency"]["read_throughput_rps"]}}
        if reads:
            res["reads"] = run_reads(work, queued, connections, seconds, rounds)
            for route, m in res["reads"]["bmf"].items():
                res["bmf"][f"service/reads/{route}"] = m
        if preview:
            res["preview"] = run_first_preview(runs, work, preview_job)
            for key, m in res["preview"]["bmf"].items():
                res["bmf"][f"service/first_preview/{key}"] = m
        return res
    finally:
        if tmp:
            tmp.cleanup()


def format_service_table(res: dict[str, Any]) -> str:
    lines = []
    if "overhead" in res:
        o = res["overhead"]
        lines.append(f"queue overhead: {o['runs']} runs of one job (direct render_job vs POST -> succeeded, "
                     f"polled every {o['poll_ms']:g} ms); median [min, max], ms")
        for key, v in o["bmf"].items():
            lines.append(f"  {key:18s} {v['value']:9.1f}  [{v['lower_value']:.1f}, {v['upper_value']:.1f}]")
        lines.append(f"  goal overhead <= {o['goal_ms']:g} ms: {'met' if o['goal_met'] else 'NOT met'}")
    if "latency" in res:
        lat = res["latency"]
        lines.append(f"API latency: {lat['queued']} queued jobs, {lat['clients']} concurrent clients, "
                     f"{lat['requests_per_route_per_client']} requests per route per client; ms")
        lines.append(f"  {'route':10s} {'requests':>8s} {'p50':>8s} {'p99':>8s} {'max':>8s}")
        for route, m in lat["bmf"].items():
            lines.append(f"  {route:10s} {m['requests']['value']:8.0f} {m['p50_ms']['value']:8.1f} "
                         f"{m['p99_ms']['value']:8.1f} {m['p99_ms']['upper_value']:8.1f}")
        lines.append(f"  reads: {lat['read_throughput_rps']:.0f} requests/s; goal read p99 <= {lat['goal_ms']:g} ms: "
                     f"{'met' if lat['goal_met'] else 'NOT met'}")
    if "reads" in res:
        rd = res["reads"]
        lines.append(f"read throughput: wrk -t1 -c{rd['connections']} -d{rd['seconds']:g}s, {rd['rounds']} rounds in "
                     f"turn, {rd['queued']} queued jobs; medians")
        lines.append(f"  {'route':10s} {'req/s':>9s} {'p99 ms':>8s} {'x bare':>7s} {'goal':>6s}")
        for k, s in rd["summary"].items():
            goal = READ_RATIO_GOALS.get(k)
            lines.append(f"  {k:10s} {s['rps']:9.0f} {s['p99_ms']:8.1f} {s.get('ratio', 1.0):7.2f} "
                         f"{(f'>={goal:g}' if goal else ''):>6s}" + (f"  ({s['non_2xx']:.0f} non-2xx)" if s["non_2xx"]
                                                                    else ""))
        lines.append("  goals: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in rd["goals"].items()))
    if "preview" in res:
        pv = res["preview"]
        r = pv["job"].get("render", {})
        lines.append(f"first preview: {pv['runs']} runs of one job ({r.get('width', 256)}x{r.get('height', 256)}, "
                     f"{r.get('spp', 16)} spp) on a warm worker, previews on and off alternated; from the claim, "
                     "median [min, max], ms")
        for key, ms in pv["bmf"].items():
            for m, v in ms.items():
                lines.append(f"  {key:12s} {m:28s} {v['value']:9.1f}  [{v['lower_value']:.1f}, {v['upper_value']:.1f}]")
        lines.append(f"  first image: {pv['first_image_before_ms']:.0f} ms before (the final one, previews off), "
                     f"{pv['first_image_after_ms']:.0f} ms after (the first preview); goal <= {pv['goal_ms']:g} ms: "
                     f"{'met' if pv['goal_met'] else 'NOT met'}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ CLI
def add_service_bench_parser(bench_parser) -> None:
    """Adds `service` to the subcommands of `hairlook bench` (``bench_parser``: its argparse parser)."""
    import argparse

    bsub = next(a for a in bench_parser._actions if isinstance(a, argparse._SubParsersAction))
    s = bsub.add_parser("service", help="the render service: queue overhead per job, API latency under load")
    s.add_argument("--runs", type=int, default=10, help="renders of the job each way (default 10)")
    s.add_argument("--queued", type=int, default=200, help="jobs queued for the latency run (default 200)")
    s.add_argument("--clients", type=int, default=50, help="concurrent clients (default 50)")
    s.add_argument("--requests", type=int, default=20,
                   help="requests per read route per client (default 20)")
    s.add_argument("--poll-ms", type=float, default=10.0, help="the client's polling interval (default 10)")
    s.add_argument("--only", choices=("overhead", "latency", "preview", "reads"), default=None,
                   help="run one of them (preview, the time from the claim to the first progressive preview, and "
                        "reads, the read routes' throughput against a bare FastAPI route with wrk, run only when "
                        "asked)")
    s.add_argument("--connections", type=int, default=50, help="wrk's connections for --only reads (default 50)")
    s.add_argument("--seconds", type=float, default=10.0, help="each wrk run of --only reads (default 10)")
    s.add_argument("--rounds", type=int, default=3, help="rounds of --only reads (default 3)")
    s.add_argument("--job", type=Path, default=None, metavar="PATH",
                   help="the job of --only preview (default examples/demo_job.json)")
    s.add_argument("--json", type=Path, default=None, metavar="PATH", help="write BMF JSON here")
    s.add_argument("--out", type=Path, default=None, help="also write the full result JSON here")
    s.set_defaults(func=_cmd_service)


def _cmd_service(args) -> int:
    for name in ("runs", "queued", "clients", "requests"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name}: must be at least 1, got {getattr(args, name)}")
    res = run_service_bench(args.runs, args.queued, args.clients, args.requests, args.poll_ms,
                            overhead=args.only in (None, "overhead"), latency=args.only in (None, "latency"),
                            preview=args.only == "preview", reads=args.only == "reads",
                            connections=args.connections, seconds=args.seconds, rounds=args.rounds,
                            preview_job=json.loads(args.job.read_text()) if args.job else None)
    for path, doc in ((args.json, res["bmf"]), (args.out, res)):
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(doc, indent=1))
    print(format_service_table(res))
    return 0
