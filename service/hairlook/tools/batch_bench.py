"""`hairlook bench batch`: what a wedge costs beyond its render work, one process per job against the warm renderer.

The batch is the lookdev wedge of the demo groom: 4 melanins x 4 longitudinal roughnesses (16 jobs) that share one
geometry. Two ways to run it, alternated ``runs`` times so that drift of a shared machine hits both alike:

* ``direct``: the jobs one after another in this process through ``render_job``: ``one_shot`` (a ``hairpt render``
  process and a fresh prepare per job: what every worker did before the warm renderer) against ``warm`` (one
  ``hairpt serve``, warmed up before the clock starts, and a prepare cache in a temporary folder);
* ``service``: a real ``hairlook serve`` (its own temporary data folder, ``--workers N``), the wedge POSTed to
  /v1/batches, timed until every job has ended, with ``HAIRLOOK_WARM_RENDERER`` false against true.

Measures (milliseconds, wall clock): ``wall`` of the batch; ``render_work``: the sum over its jobs of the frame's
GPU passes (``opaque_primary + hair_primary + path_tracing``: what no cache can save); ``wall / render_work``;
``overhead_per_job`` = (wall - render_work) / jobs; and, for the warm runs, the geometry cache's hit rate. The
batch is sent once the service's workers have registered (they register after their renderer's warm-up), so
neither configuration pays a start-up in the timed wall. Results are BMF JSON as in bench.py.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from hairlook.prepare.cache import PrepareCache
from hairlook.renderer import RendererSession, render_job

MELANINS = (0.1, 0.35, 0.6, 0.85)
ROUGHNESSES = (0.15, 0.3, 0.45, 0.6)
WORK_PASSES = ("opaque_primary", "hair_primary", "path_tracing")
JOB_TIMEOUT_S = 600.0


def demo_job(width: int, height: int, spp: int) -> dict[str, Any]:
    """examples/demo_job.json's scene (2 000 wavy strands x 16 segments on a head sphere) at this size."""
    return {
        "scene": {
            "grooms": [{"source": "builtin:wavy?strands=2000&segments=16&seed=7",
                        "material": {"model": "far_field", "melanin": 0.5, "longitudinal_roughness": 0.3,
                                     "azimuthal_roughness": 0.3}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
            "camera": {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                       "focal_length_mm": 40, "sensor_width_mm": 36},
            "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
            "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
        },
        "geometry": {"mode": "auto"},
        "render": {"width": width, "height": height, "spp": spp, "seed": 1, "reuse": False},
    }


WEDGE = [{"path": "scene.grooms.0.material.melanin", "values": list(MELANINS)},
         {"path": "scene.grooms.0.material.longitudinal_roughness", "values": list(ROUGHNESSES)}]


def wedge_jobs(width: int, height: int, spp: int) -> list[dict[str, Any]]:
    jobs = []
    for m in MELANINS:
        for r in ROUGHNESSES:
            j = demo_job(width, height, spp)
            j["scene"]["grooms"][0]["material"].update(melanin=m, longitudinal_roughness=r)
            jobs.append(j)
    return jobs


def render_work_ms(metrics: dict[str, Any]) -> float:
    t = metrics.get("timings_ms", {})
    return float(sum(float(t.get(k, 0.0)) for k in WORK_PASSES))


def _summary(wall_ms: float, metrics: list[dict[str, Any]]) -> dict[str, float]:
    work = sum(render_work_ms(m) for m in metrics)
    hits = [bool(m.get("cache", {}).get("geometry", {}).get("hit")) for m in metrics]
    return {"wall": wall_ms, "render_work": work, "ratio": wall_ms / work if work > 0 else float("nan"),
            "overhead_per_job": (wall_ms - work) / max(1, len(metrics)),
            "geometry_hit_rate": sum(hits) / max(1, len(hits))}


def run_direct(jobs: list[dict[str, Any]], warm: bool, work: Path, exe: str | None = None,
               device: str | None = None, session: RendererSession | None = None) -> dict[str, float]:
    """The jobs one after another through render_job (``warm``: on ``session`` with a fresh prepare cache)."""
    cache = PrepareCache(work / "prepare-cache") if warm else None
    metrics = []
    t0 = time.perf_counter()
    for i, job in enumerate(jobs):
        r = render_job(job, work / f"job{i:02d}", job_path=work / "job.json", exe=exe, device=device,
                       session=session if warm else None, prepare_cache=cache)
        metrics.append(r.metrics)
    return _summary((time.perf_counter() - t0) * 1e3, metrics)


def run_service(width: int, height: int, spp: int, warm: bool, work: Path, workers: int = 1,
                ready_s: float = 0.0) -> dict[str, float]:
    """The wedge as one batch through a real `hairlook serve` (warm renderer on or off)."""
    import httpx

    from hairlook.tools.service_bench import Service

    os.environ["HAIRLOOK_WARM_RENDERER"] = "true" if warm else "false"
    work.mkdir(parents=True, exist_ok=True)
    try:
        with Service(work / ("warm" if warm else "cold"), workers) as svc, \
                httpx.Client(base_url=svc.url, timeout=30.0) as c:
            deadline = time.monotonic() + 120   # the workers register once their renderer is warm
            while sum(1 for w in c.get("/v1/workers").json()["workers"] if w.get("embedded")) < workers:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the workers did not register:\n{svc.log_tail()}")
                time.sleep(0.05)
            if ready_s > 0:
                time.sleep(ready_s)
            t0_wall = time.time()
            r = c.post("/v1/batches", json={"job": demo_job(width, height, spp), "wedge": WEDGE})
            r.raise_for_status()
            batch, ids = r.json()["id"], r.json()["job_ids"]
            deadline = time.monotonic() + JOB_TIMEOUT_S
            # Polled slowly (the API shares the machine's cores with the renderer); the batch's end is the last
            # job's finished_at, the service's own clock (this machine's), not when the client looked.
            while True:
                page = c.get("/v1/jobs", params={"batch": batch, "limit": 100}).json()
                states = [j["status"] for j in page["jobs"]]
                if any(st in ("failed", "canceled") for st in states):
                    raise RuntimeError(f"a job of the batch did not succeed: {states}\n{svc.log_tail()}")
                if len(states) == len(ids) and all(st == "succeeded" for st in states):
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the batch did not end in {JOB_TIMEOUT_S:.0f} s")
                time.sleep(0.25)
            end = max(datetime.fromisoformat(j["finished_at"]).timestamp() for j in page["jobs"])
            wall = (end - t0_wall) * 1e3
            metrics = [c.get(f"/v1/jobs/{jid}/outputs/metrics.json").json() for jid in ids]
    finally:
        os.environ.pop("HAIRLOOK_WARM_RENDERER", None)
    return _summary(wall, metrics)


def _bmf(runs: dict[str, list[dict[str, float]]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, results in runs.items():
        out[name] = {}
        for measure in ("wall", "render_work", "ratio", "overhead_per_job", "geometry_hit_rate"):
            vals = [r[measure] for r in results]
            out[name][measure] = {"value": statistics.median(vals), "lower_value": min(vals),
                                  "upper_value": max(vals)}
    return out


def run_batch_bench(width: int = 64, height: int = 64, spp: int = 2, runs: int = 3, service: bool = True,
                    direct: bool = True, workers: int = 1, ready_s: float = 0.0,
                    exe: str | None = None, device: str | None = None) -> dict[str, Any]:
    """Alternated runs of each configuration; medians and bounds per measure (BMF), plus the warm/cold ratios."""
    jobs = wedge_jobs(width, height, spp)
    results: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="hairlook-batch-bench-") as tmp:
        root = Path(tmp)
        session = None
        t_start = 0.0
        if direct:
            session = RendererSession(exe=exe, device=device)
            t = time.perf_counter()
            session.start()   # start-up and warm-up outside the timed runs
            t_start = (time.perf_counter() - t) * 1e3
        try:
            for k in range(runs):
                if direct:
                    for warm in (False, True):
                        name = f"direct_{'warm' if warm else 'one_shot'}_{width}x{height}_{spp}spp"
                        results.setdefault(name, []).append(
                            run_direct(jobs, warm, root / f"d{k}{int(warm)}", exe, device, session))
                if service:
                    for warm in (False, True):
                        name = f"service_{'warm' if warm else 'one_shot'}_{width}x{height}_{spp}spp_w{workers}"
                        results.setdefault(name, []).append(
                            run_service(width, height, spp, warm, root / f"s{k}{int(warm)}", workers, ready_s))
        finally:
            if session is not None:
                session.close()
    bmf = _bmf(results)
    ratios = {}
    for name in list(bmf):
        if "_warm_" in name:
            cold = name.replace("_warm_", "_one_shot_")
            ratios[name] = bmf[cold]["wall"]["value"] / bmf[name]["wall"]["value"]
    return {"bmf": bmf, "speedup_wall": ratios, "session_start_ms": t_start,
            "params": {"width": width, "height": height, "spp": spp, "runs": runs, "workers": workers,
                       "jobs": len(jobs)}}


def format_batch_table(res: dict[str, Any]) -> str:
    rows = [f"{'configuration':44s} {'wall ms':>9s} {'work ms':>9s} {'wall/work':>9s} {'ovh/job ms':>10s} "
            f"{'hit rate':>8s}"]
    for name, m in res["bmf"].items():
        rows.append(f"{name:44s} {m['wall']['value']:9.0f} {m['render_work']['value']:9.0f} "
                    f"{m['ratio']['value']:9.2f} {m['overhead_per_job']['value']:10.1f} "
                    f"{m['geometry_hit_rate']['value']:8.2f}")
    for name, r in res["speedup_wall"].items():
        rows.append(f"one-shot / warm wall ({name}): {r:.2f}x")
    rows.append(f"warm renderer start-up and warm-up (not in the runs): {res['session_start_ms']:.0f} ms")
    return "\n".join(rows)


def add_batch_bench_parser(bench_parser) -> None:
    """Adds `batch` to the subcommands of `hairlook bench` (``bench_parser``: its argparse parser)."""
    import argparse

    bsub = next(a for a in bench_parser._actions if isinstance(a, argparse._SubParsersAction))
    b = bsub.add_parser("batch", help="a 16-job material wedge: per-job overhead, one-shot against the warm renderer")
    b.add_argument("--width", type=int, default=64)
    b.add_argument("--height", type=int, default=64)
    b.add_argument("--spp", type=int, default=2)
    b.add_argument("--runs", type=int, default=3, help="alternated runs of each configuration (default 3)")
    b.add_argument("--workers", type=int, default=1, help="embedded workers of the service runs (default 1)")
    b.add_argument("--only", choices=("direct", "service"), default=None, help="run one of the two")
    b.add_argument("--ready-s", type=float, default=0.0,
                   help="seconds the service gets to warm up before the batch (default 0)")
    b.add_argument("--device", default=None, help="hairpt device index or UUID (direct runs)")
    b.add_argument("--json", type=Path, default=None, metavar="PATH", help="write BMF JSON here")
    b.add_argument("--out", type=Path, default=None, help="also write the full result JSON here")
    b.set_defaults(func=_cmd_batch)


def _cmd_batch(args) -> int:
    res = run_batch_bench(args.width, args.height, args.spp, args.runs, service=args.only != "direct",
                          direct=args.only != "service", workers=args.workers, ready_s=args.ready_s,
                          device=args.device)
    print(format_batch_table(res))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res["bmf"], indent=2) + "\n")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0
