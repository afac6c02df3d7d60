"""hairlook command line: job validation/schema, scene preparation, rendering through hairpt, devices."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .errors import AssetError, RendererNotFound, hairpt_not_found
from .job import JobError, job_json_schema_text, load_job

REPO_ROOT = Path(__file__).resolve().parents[2]
EXIT_BAD_INPUT = 2
EXIT_NO_RENDERER = 127




def find_hairpt() -> str | None:
    """Renderer binary: $HAIRLOOK_HAIRPT (if it is an executable file), else <repo>/build/hairpt, else hairpt on
    PATH; None if there is none."""
    env = os.environ.get("HAIRLOOK_HAIRPT")
    if env:  # named explicitly: that one or none (hairpt_not_found says why)
        return env if os.path.isfile(env) and os.access(env, os.X_OK) else None
    local = REPO_ROOT / "build" / "hairpt"
    if local.is_file() and os.access(local, os.X_OK):
        return str(local)
    return shutil.which("hairpt")


def _err(msg: str) -> None:
    print(msg, file=sys.stderr)


# ------------------------------------------------------------------------------------------------ job
def cmd_job_validate(args: argparse.Namespace) -> int:
    try:
        load_job(args.job)
    except JobError as e:
        print(str(e))
        return EXIT_BAD_INPUT
    print("ok")
    return 0


def cmd_job_schema(args: argparse.Namespace) -> int:
    text = job_json_schema_text()
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


# ------------------------------------------------------------------------------------------------ prepare
def cmd_prepare(args: argparse.Namespace) -> int:
    from .prepare import prepare

    try:
        t0 = time.perf_counter()
        path = prepare(args.job, args.out)
    except (JobError, AssetError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    if not args.quiet:
        print(f"prepared {path} in {time.perf_counter() - t0:.2f} s")
    return 0


# ------------------------------------------------------------------------------------------------ render
def _pump_stderr(stream, sink: list[str]) -> None:
    for line in stream:
        sink.append(line)


def run_renderer(cmd: list[str], quiet: bool = False) -> tuple[int, dict | None, str, float]:
    """Run hairpt, driving a tqdm bar from its JSON progress lines. Returns (rc, done event, stderr, seconds)."""
    from tqdm import tqdm

    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    err_lines: list[str] = []
    t = threading.Thread(target=_pump_stderr, args=(proc.stderr, err_lines), daemon=True)
    t.start()
    bar = None
    done = None
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.strip()
            if not line:
                continue
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                if not quiet:
                    _err(line)
                continue
            if not isinstance(ev, dict):
                continue
            if ev.get("event") == "progress":
                if bar is None and not quiet:
                    bar = tqdm(total=int(ev.get("spp") or 0) or None, unit="spp", file=sys.stderr,
                               desc="render", dynamic_ncols=True)
                if bar is not None:
                    bar.n = int(ev.get("samples", 0))
                    bar.set_postfix_str(f"batch {ev.get('batch')}/{ev.get('batches')}", refresh=False)
                    bar.refresh()
            elif ev.get("event") == "done":
                done = ev
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        raise
    finally:
        rc = proc.wait()
        t.join(timeout=5)
        if bar is not None:
            bar.close()
    return rc, done, "".join(err_lines), time.monotonic() - t0


def cmd_render(args: argparse.Namespace) -> int:
    from .prepare import prepare

    out = Path(args.out)
    try:
        scene = prepare(args.job, out / "prepared")
    except (JobError, AssetError) as e:
        _err(str(e))
        return EXIT_BAD_INPUT
    exe = find_hairpt()
    if exe is None:
        _err(hairpt_not_found())
        return EXIT_NO_RENDERER
    cmd = [exe, "render", str(scene), "--out", str(out)]
    if args.device is not None:
        cmd += ["--device", str(args.device)]
    try:
        rc, done, stderr, secs = run_renderer(cmd, quiet=args.quiet)
    except OSError as e:
        _err(f"cannot run renderer {exe}: {e}")
        return EXIT_NO_RENDERER
    if rc < 0:
        _err(f"renderer terminated by signal {-rc} after {secs:.1f} s")
        if stderr.strip():
            _err(stderr.rstrip())
        return 128 + (-rc)
    if rc != 0:
        _err(stderr.strip() or f"renderer failed with exit code {rc}")
        return rc
    if stderr.strip() and not args.quiet:
        _err(stderr.rstrip())
    exr = Path(done["exr"]) if done and done.get("exr") else out / "render.exr"
    metrics = Path(done["metrics"]) if done and done.get("metrics") else out / "metrics.json"
    denoised = None
    if load_job(args.job).render.denoise:
        from .denoise import DenoiseError, denoise_exr, read_denoised

        try:
            info = denoise_exr(exr, metrics)
            from .images import tonemap_preview, write_png

            denoised = out / "render_denoised.png"
            write_png(denoised, tonemap_preview(read_denoised(exr), args.exposure))
        except (DenoiseError, OSError) as e:
            _err(f"render finished but denoising failed: {e}")
            return 1
        if not args.quiet:
            _err(f"denoised in {info['ms']:.0f} ms (guides: {', '.join(info['guides']) or 'none'})")
    preview = out / "render.png"
    try:
        from .images import exr_to_png

        exr_to_png(exr, preview, exposure=args.exposure)
    except OSError as e:
        _err(f"render finished but the preview failed: {e}")
        preview = None
    print(f"exr: {exr}")
    print(f"metrics: {metrics}")
    if preview is not None:
        print(f"preview: {preview}")
    if denoised is not None:
        print(f"denoised preview: {denoised}")
    return 0


def _guarded(call, bad_input: type[Exception]):
    """(result, 0) of call(), or (None, exit code) with the error on stderr: bad jobs, assets or arguments
    (JobError, AssetError, `bad_input`) -> EXIT_BAD_INPUT, no renderer -> EXIT_NO_RENDERER, a failed render -> 1."""
    try:
        return call(), 0
    except (JobError, AssetError, bad_input) as e:
        _err(str(e))
        return None, EXIT_BAD_INPUT
    except RendererNotFound as e:
        _err(str(e))
        return None, EXIT_NO_RENDERER
    except RuntimeError as e:
        _err(str(e))
        return None, 1


# ------------------------------------------------------------------------------------------------ wedge
def cmd_wedge(args: argparse.Namespace) -> int:
    from .wedge import WedgeError, run_wedge

    result, code = _guarded(lambda: run_wedge(args.job, args.set or [], args.out, device=args.device,
                                               exposure=args.exposure, quiet=args.quiet), WedgeError)
    if result is None:
        return code
    print(f"renders: {len(result['renders'])}")
    print(f"contact sheet: {result['contact_sheet']}")
    print(f"wedge: {Path(args.out) / 'wedge.json'}")
    return 0


# ------------------------------------------------------------------------------------------------ trade
def cmd_trade(args: argparse.Namespace) -> int:
    from .trade import TradeError, run_trade

    result, code = _guarded(lambda: run_trade(job=args.job, out=args.out, quick=args.quick, seeds=args.seeds,
                                               ref_spp=args.ref_spp, size=args.size, device=args.device,
                                               budgets_ms=args.budget, refresh_reference=args.refresh_reference,
                                               progress=not (args.quiet or args.json)), TradeError)
    if result is None:
        return code
    if args.json:
        print(json.dumps({"rows": result["rows"]}, indent=1))
    else:
        from .trade import format_table

        print(format_table(result["rows"]))
        for k in ("csv", "bmf", "plot", "report"):
            print(f"{k}: {result['files'][k]}")
    return 0


# ------------------------------------------------------------------------------------------------ devices
def cmd_devices(args: argparse.Namespace) -> int:
    exe = find_hairpt()
    if exe is None:
        _err(hairpt_not_found())
        return EXIT_NO_RENDERER
    proc = subprocess.run([exe, "devices", "--json"], capture_output=True, text=True)
    if proc.returncode != 0:
        _err(proc.stderr.strip() or f"hairpt devices failed with exit code {proc.returncode}")
        return proc.returncode if proc.returncode > 0 else 128 - proc.returncode
    if args.json:
        sys.stdout.write(proc.stdout)
        return 0
    try:
        data = json.loads(proc.stdout)
    except json.JSONDecodeError:
        _err("hairpt devices --json printed invalid JSON")
        sys.stdout.write(proc.stdout)
        return 1
    devices = data.get("devices", data) if isinstance(data, dict) else data
    if not isinstance(devices, list) or not devices:
        print("no Vulkan devices")
        return 0
    keys: list[str] = []
    for d in devices:
        for k in d:
            if k not in keys and not isinstance(d[k], dict | list):
                keys.append(k)
    rows = [[str(d.get(k, "")) for k in keys] for d in devices]
    widths = [max(len(k), *(len(r[i]) for r in rows)) for i, k in enumerate(keys)]
    print("  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True)))
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))
    return 0


# ------------------------------------------------------------------------------------------------ bsdf
def cmd_bsdf_furnace(args: argparse.Namespace) -> int:
    from .bsdf import BsdfProbe, ProbeError, format_furnace_table, furnace_table

    exe = find_hairpt()
    if exe is None:
        _err(hairpt_not_found())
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

    p = sub.add_parser("prepare", help="prepare a job for the renderer (scene.json + binary arrays)")
    p.add_argument("job")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_prepare)

    r = sub.add_parser("render", help="prepare and render a job with hairpt")
    r.add_argument("job")
    r.add_argument("--out", required=True, help="output directory (render.exr, metrics.json, render.png)")
    r.add_argument("--device", type=int, default=None, help="Vulkan device index")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--exposure", type=float, default=0.0, help="preview exposure in stops")
    r.set_defaults(func=cmd_render)

    w = sub.add_parser("wedge", help="render every combination of job settings; contact sheet + wedge.json")
    w.add_argument("job")
    w.add_argument("--set", action="append", metavar="PATH=V1,V2,...",
                   help="dotted job path and its values (JSON where they parse); 'material.X' applies to every "
                        "groom; repeat for more axes (the last one gives the sheet's columns)")
    w.add_argument("--out", required=True, help="output directory (one folder per render, contact_sheet.png, "
                                                "wedge.json)")
    w.add_argument("--device", type=int, default=None, help="Vulkan device index")
    w.add_argument("--exposure", type=float, default=0.0, help="preview exposure in stops")
    w.add_argument("--quiet", action="store_true")
    w.set_defaults(func=cmd_wedge)

    t = sub.add_parser("trade", help="speed vs accuracy: sweep quality knobs against a cached reference; "
                                     "table (CSV + BMF JSON), Pareto plot and report")
    t.add_argument("job", nargs="?", default=None, help="job to sweep (default: the standard scene)")
    t.add_argument("--out", default=str(REPO_ROOT / "out" / "trade"),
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

    from .bench import add_bench_parser

    add_bench_parser(sub)
    d = sub.add_parser("devices", help="list Vulkan devices (hairpt devices --json)")
    d.add_argument("--json", action="store_true", help="print the raw JSON")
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
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
