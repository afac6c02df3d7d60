"""hairlook command line: job validation/schema, scene preparation, rendering through hairpt, devices."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from hairlook.assets.access import AccessPolicy
from hairlook.config import settings
from hairlook.errors import AssetError
from hairlook.images.denoise import DenoiseError
from hairlook.renderer import Progress, RendererNotFound, RenderFailed, find_hairpt, list_devices, render_job
from hairlook.renderer.locate import not_found_message
from hairlook.renderer.render import OutputInUse
from hairlook.schema.job import JobError, job_json_schema_text, load_job
from hairlook.schema.limits import Budget
from hairlook.schema.scene import scene_json_schema_text

EXIT_BAD_INPUT = 2
EXIT_NO_RENDERER = 127


def _err(msg: str) -> None:
    print(msg, file=sys.stderr)


class Terminated(BaseException):
    """SIGTERM arrived: unwinds like Ctrl-C, so the renderer's process group is stopped on the way out."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def _exposure(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of stops") from None
    if not -32.0 <= v <= 32.0:
        raise argparse.ArgumentTypeError(f"{text} is outside the allowed range [-32, 32] stops")
    return v


def _output_dir(text: str) -> str:
    """--out: a folder, or a path one can be made at (made later, only once the input is valid)."""
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"cannot create {text}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot create {text}: {parent} is not writable")
    return text


def _exit_code(e: RenderFailed) -> int:
    """A failed render's exit code: 128 + N for a signal (as a shell reports it), else hairpt's, else 1."""
    if e.exit_code is not None and e.exit_code < 0:
        return 128 - e.exit_code
    return e.exit_code if e.exit_code else 1


# ------------------------------------------------------------------------------------------------ job
def _inputs() -> tuple[AccessPolicy, Budget]:
    """What a local command may read and how much: HAIRLOOK_ASSET_ROOTS and the HAIRLOOK_MAX_* limits."""
    s = settings()
    return AccessPolicy.from_settings(s), Budget.from_settings(s)


def cmd_job_validate(args: argparse.Namespace) -> int:
    try:
        load_job(args.job, max_bytes=settings().max_job_bytes)
    except JobError as e:
        print(str(e))
        return EXIT_BAD_INPUT
    print("ok")
    return 0


def cmd_job_schema(args: argparse.Namespace) -> int:
    text = scene_json_schema_text() if args.command == "scene" else job_json_schema_text()
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


# ------------------------------------------------------------------------------------------------ prepare
def cmd_prepare(args: argparse.Namespace) -> int:
    from hairlook.prepare.pipeline import prepare

    t0 = time.perf_counter()
    policy, budget = _inputs()
    path, code = _guarded(lambda: prepare(args.job, args.out, policy=policy, budget=budget))
    if path is None:
        return code
    if not args.quiet:
        print(f"prepared {path} in {time.perf_counter() - t0:.2f} s")
    return 0


# ------------------------------------------------------------------------------------------------ render
class _Bar:
    """A tqdm bar on stderr driven by render progress (created at the first progress event)."""

    def __init__(self, quiet: bool):
        self.quiet, self.bar = quiet, None

    def __call__(self, p: Progress) -> None:
        if self.quiet:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=p.spp or None, unit="spp", file=sys.stderr, desc="render", dynamic_ncols=True)
        self.bar.n = p.samples
        self.bar.set_postfix_str(f"batch {p.batch}/{p.batches}", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_render(args: argparse.Namespace) -> int:
    bar = _Bar(args.quiet)

    def run():
        try:
            policy, budget = _inputs()
            return render_job(args.job, args.out, device=args.device, exposure=args.exposure, on_progress=bar,
                              timeout_s=args.time_limit, policy=policy, budget=budget)
        except DenoiseError as e:
            raise RenderFailed("internal", f"render finished but denoising failed: {e}") from e
        finally:
            bar.close()

    r, code = _guarded(run)
    if r is None:
        return code
    if r.stderr.strip() and not args.quiet:
        _err(r.stderr.rstrip())
    if r.denoise is not None and not args.quiet:
        _err(f"denoised in {r.denoise['ms']:.0f} ms (guides: {', '.join(r.denoise['guides']) or 'none'})")
    print(f"exr: {r.exr}")
    print(f"metrics: {r.metrics_path}")
    if r.preview is not None:
        print(f"preview: {r.preview}")
    if r.denoised_preview is not None:
        print(f"denoised preview: {r.denoised_preview}")
    return 0


def _guarded(call, bad_input: tuple[type[Exception], ...] = ()) -> tuple[object, int]:
    """(result, 0) of call(), or (None, exit code) with the error on stderr: bad jobs, assets or arguments
    -> EXIT_BAD_INPUT, no renderer -> EXIT_NO_RENDERER, a failed render -> its code (_exit_code)."""
    try:
        return call(), 0
    except (JobError, AssetError, *bad_input) as e:
        _err(str(e))
        return None, EXIT_BAD_INPUT
    except RendererNotFound as e:
        _err(str(e))
        return None, EXIT_NO_RENDERER
    except RenderFailed as e:
        _err(str(e))
        if e.kind != "signal" and e.stderr.strip() and e.stderr.strip() not in str(e):
            _err(e.stderr.rstrip())
        return None, _exit_code(e)
    except OutputInUse as e:
        _err(e.strerror)
        return None, EXIT_BAD_INPUT
    except OSError as e:            # a full disk, a folder removed under us: one line, not a traceback
        where = f": {e.filename}" if e.filename else ""
        _err(f"hairlook: {e.strerror or e}{where}")
        return None, 1


# ------------------------------------------------------------------------------------------------ wedge
def cmd_wedge(args: argparse.Namespace) -> int:
    from hairlook.batches.wedge import WedgeError
    from hairlook.tools.wedge import run_wedge

    result, code = _guarded(lambda: run_wedge(args.job, args.set or [], args.out, device=args.device,
                                               exposure=args.exposure, quiet=args.quiet), (WedgeError,))
    if result is None:
        return code
    print(f"renders: {len(result['renders'])}")
    print(f"contact sheet: {result['contact_sheet']}")
    print(f"wedge: {Path(args.out) / 'wedge.json'}")
    return 0


# ------------------------------------------------------------------------------------------------ trade
def cmd_trade(args: argparse.Namespace) -> int:
    from hairlook.tools.trade import TradeError, run_trade

    result, code = _guarded(lambda: run_trade(job=args.job, out=args.out, quick=args.quick, seeds=args.seeds,
                                               ref_spp=args.ref_spp, size=args.size, device=args.device,
                                               budgets_ms=args.budget, refresh_reference=args.refresh_reference,
                                               progress=not (args.quiet or args.json)), (TradeError,))
    if result is None:
        return code
    if args.json:
        print(json.dumps({"rows": result["rows"]}, indent=1))
    else:
        from hairlook.tools.trade import format_table

        print(format_table(result["rows"]))
        for k in ("csv", "bmf", "plot", "report"):
            print(f"{k}: {result['files'][k]}")
    return 0


# ------------------------------------------------------------------------------------------------ devices
def cmd_devices(args: argparse.Namespace) -> int:
    listing, code = _guarded(lambda: list_devices(device=args.device))
    if listing is None:
        return code
    if args.json:
        print(listing.model_dump_json(indent=2))
        return 0
    if not listing.devices:
        print("no Vulkan devices")
        return 0
    cols = ("index", "name", "backend", "type", "can_trace", "native_lss", "uuid")
    rows = [[str(getattr(d, c)) for c in cols] for d in listing.devices]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  " + "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for d, r in zip(listing.devices, rows, strict=True):
        mark = "* " if d.selected else "  "
        print(mark + "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True))
              + (f"  ({d.reason})" if d.reason else ""))
    return 0


# ------------------------------------------------------------------------------------------------ bsdf
def cmd_bsdf_furnace(args: argparse.Namespace) -> int:
    from hairlook.tools.bsdf_probe import BsdfProbe, ProbeError, format_furnace_table, furnace_table

    exe = find_hairpt()
    if exe is None:
        _err(not_found_message())
        return EXIT_NO_RENDERER
    if args.samples is not None and args.samples < 64:
        _err("--samples must be at least 64")
        return EXIT_BAD_INPUT
    try:
        table = furnace_table(args.model, probe=BsdfProbe(exe, args.device), samples=args.samples, seed=args.seed)
    except ProbeError as e:
        _err(str(e))
        return 1
    if args.json:
        print(json.dumps(table, indent=1))
    else:
        print(format_furnace_table(table))
    return 0


# ------------------------------------------------------------------------------------------------ main
def cmd_serve(args: argparse.Namespace) -> int:
    """The REST API with the embedded worker pool in this process (uvicorn); Ctrl-C / SIGTERM stop the renders
    (their jobs go back to the queue) and exit."""
    import logging

    import uvicorn

    from hairlook.api.app import create_app
    from hairlook.config import Settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = Settings()
        app = create_app(settings, workers=args.workers)
    except ValueError as e:   # a setting refused (pydantic's ValidationError is a ValueError): nothing started
        _err(f"hairlook serve: refused to start: {e}")
        return EXIT_BAD_INPUT
    # uvicorn bounds what it can: connections and requests in flight (503 beyond), idle keep-alive connections;
    # it has no timeout for a request's headers or body, so a deployment facing the internet puts a proxy with
    # those timeouts in front (api/README.md, "Deployment")
    server = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port, log_level="info",
                                           timeout_graceful_shutdown=5, limit_concurrency=settings.max_connections,
                                           timeout_keep_alive=settings.keep_alive_s))
    try:
        server.run()   # handles SIGINT / SIGTERM itself: lifespan shutdown stops the workers, then re-raises
    except (KeyboardInterrupt, Terminated):
        pass
    _err("hairlook serve: stopped")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    """A distributed render worker (Celery, Redis broker) on one device; it talks to the API over HTTP."""
    import logging

    from hairlook.config import Settings
    from hairlook.worker.celery_worker import run_worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)   # one line per heartbeat otherwise
    overrides = {k: v for k, v in (("server", args.server), ("broker_url", args.broker)) if v}
    settings = Settings(**overrides)
    queues = [q.strip() for q in args.queues.split(",") if q.strip()] if args.queues else None
    try:
        return run_worker(settings, device=args.device, queues=queues, loglevel=args.loglevel)
    except ValueError as e:
        _err(f"hairlook worker: {e}")
        return EXIT_BAD_INPUT
    except RendererNotFound as e:
        _err(f"hairlook worker: {e}")
        return EXIT_NO_RENDERER


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hairlook", description="Headless hair path-tracing render service.")
    sub = ap.add_subparsers(dest="command", required=True)

    job = sub.add_parser("job", help="job file tools")
    jsub = job.add_subparsers(dest="job_command", required=True)
    v = jsub.add_parser("validate", help="validate a job file (prints 'ok' or the errors, exit 2)")
    v.add_argument("job")
    v.set_defaults(func=cmd_job_validate)
    s = jsub.add_parser("schema", help="print the job JSON Schema")
    s.add_argument("--out", help="write to this file instead of stdout")
    s.set_defaults(func=cmd_job_schema)
    from hairlook.client.commands import add_client_parsers

    add_client_parsers(sub, jsub)   # submit, jobs; job show, job cancel (HTTP to a running service)
    scene = sub.add_parser("scene", help="prepared scene (scene.json) tools")
    ssub = scene.add_subparsers(dest="scene_command", required=True)
    s = ssub.add_parser("schema", help="print the scene.json JSON Schema (what hairpt reads)")
    s.add_argument("--out", help="write to this file instead of stdout")
    s.set_defaults(func=cmd_job_schema)

    p = sub.add_parser("prepare", help="prepare a job for the renderer (scene.json + binary arrays)")
    p.add_argument("job")
    p.add_argument("--out", required=True, type=_output_dir, help="output directory")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_prepare)

    r = sub.add_parser("render", help="prepare and render a job with hairpt")
    r.add_argument("job")
    r.add_argument("--out", required=True, type=_output_dir,
                   help="output directory (render.exr, metrics.json, render.png)")
    r.add_argument("--device", default=None, help="Vulkan device: index or UUID (hairlook devices)")
    r.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop the renderer after S seconds (exit 1, 'time limit' in the message)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--exposure", type=_exposure, default=0.0, help="preview exposure in stops, [-32, 32]")
    r.set_defaults(func=cmd_render)

    w = sub.add_parser("wedge", help="render every combination of job settings; contact sheet + wedge.json")
    w.add_argument("job")
    w.add_argument("--set", action="append", metavar="PATH=V1,V2,...",
                   help="dotted job path and its values (JSON where they parse); 'material.X' applies to every "
                        "groom; repeat for more axes (the last one gives the sheet's columns)")
    w.add_argument("--out", required=True, type=_output_dir, help="output directory (one folder per render, contact_sheet.png, "
                                                "wedge.json)")
    w.add_argument("--device", type=int, default=None, help="Vulkan device index")
    w.add_argument("--exposure", type=_exposure, default=0.0, help="preview exposure in stops, [-32, 32]")
    w.add_argument("--quiet", action="store_true")
    w.set_defaults(func=cmd_wedge)

    t = sub.add_parser("trade", help="speed vs accuracy: sweep quality knobs against a cached reference; "
                                     "table (CSV + BMF JSON), Pareto plot and report")
    t.add_argument("job", nargs="?", default=None, help="job to sweep (default: the standard scene)")
    t.add_argument("--out", default="out/trade",
                   help="output directory (default out/trade; the reference is cached under OUT/cache)")
    t.add_argument("--quick", action="store_true", help="few settings, small image, 2 seeds (fits CI)")
    t.add_argument("--seeds", type=int, default=None, help="renders per setting with different seeds "
                                                           "(bias vs noise; default 2 quick, 3 full)")
    t.add_argument("--ref-spp", type=int, default=None, help="reference samples per pixel")
    t.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=None, help="override image size")
    t.add_argument("--budget", type=float, action="append", default=None, metavar="MS",
                   help="time budget in ms for the report's recommendations (repeatable)")
    t.add_argument("--refresh-reference", action="store_true", help="re-render the cached reference")
    t.add_argument("--device", type=int, default=None, help="Vulkan device index")
    t.add_argument("--json", action="store_true", help='print {"rows": [...]} instead of the table')
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_trade)

    from hairlook.tools.batch_bench import add_batch_bench_parser
    from hairlook.tools.bench import add_bench_parser
    from hairlook.tools.budget_bench import add_budget_bench_parser
    from hairlook.tools.service_bench import add_service_bench_parser

    add_bench_parser(sub)
    add_service_bench_parser(sub.choices["bench"])   # hairlook bench service
    add_batch_bench_parser(sub.choices["bench"])     # hairlook bench batch
    add_budget_bench_parser(sub.choices["bench"])    # hairlook bench budget
    sv = sub.add_parser("serve", help="run the REST API and the embedded render workers")
    sv.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    sv.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free port)")
    sv.add_argument("--workers", type=int, default=None,
                    help="embedded render workers (default HAIRLOOK_WORKERS, else one per usable device; 0: none)")
    sv.set_defaults(func=cmd_serve)

    wk = sub.add_parser("worker", help="run a distributed render worker (Celery + Redis; HAIRLOOK_QUEUE=celery "
                                       "on the API) on one device")
    wk.add_argument("--device", default=None,
                    help="hairpt device index or UUID (default: the first that can trace); one worker per GPU")
    wk.add_argument("--queues", default=None,
                    help="comma-separated Celery queues (default: hairlook.any and one per capability of the "
                         "device, e.g. hairlook.gpu, hairlook.native_lss, hairlook.lavapipe)")
    wk.add_argument("--server", default=None, help="the API's URL (default HAIRLOOK_SERVER)")
    wk.add_argument("--broker", default=None, help="the broker's URL (default HAIRLOOK_BROKER_URL)")
    wk.add_argument("--loglevel", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    wk.set_defaults(func=cmd_worker)

    d = sub.add_parser("devices", help="list Vulkan devices (hairpt devices --json)")
    d.add_argument("--json", action="store_true", help="print the JSON document (docs/RENDERER.md)")
    d.add_argument("--device", default=None, help="mark this device (index or UUID) as the selected one")
    d.set_defaults(func=cmd_devices)

    b = sub.add_parser("bsdf", help="hair BSDF checks on the shipped shader code (hairpt probe-bsdf)")
    bsub = b.add_subparsers(dest="bsdf_command", required=True)
    f = bsub.add_parser("furnace", help="white-furnace table at sigma_a = 0 (uniform and importance-sampled)")
    f.add_argument("--model", choices=["chiang", "far_field"], default="chiang")
    f.add_argument("--json", action="store_true", help="print JSON {model, rows: [...]}")
    f.add_argument("--samples", type=int, default=None,
                   help="directions per estimate of each row (default: 4 x 128 x 256 uniform, 16384 sampled)")
    f.add_argument("--seed", type=int, default=1, help="seed of the deterministic sample sequences")
    f.add_argument("--device", type=int, default=None, help="Vulkan device index")
    f.set_defaults(func=cmd_bsdf_furnace)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if threading.current_thread() is threading.main_thread() \
        else None
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        _err("hairlook: interrupted")
        return 130
    except Terminated:
        _err("hairlook: terminated")
        return 128 + signal.SIGTERM
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    raise SystemExit(main())
