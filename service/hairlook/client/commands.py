"""The client commands of the hairlook CLI: ``submit``, ``jobs``, ``job show`` and ``job cancel``, each a request
to a running ``hairlook serve`` over HTTP (hairlook.client.http).

The service is --server, else HAIRLOOK_SERVER (Settings.server); the token is --token, else the first of
HAIRLOOK_API_TOKEN. Exit codes: 0 done, 1 the job failed or was canceled (or an output could not be written),
2 the service refused the request (4xx: its detail and field errors on stderr; 401: a token is needed) or a local
input is bad, 3 the service cannot be reached, 4 the service failed (5xx) or answered with a body that is not its
contract's (hairlook.contract).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:   # the HTTP client (httpx) and the contract load only when a client command runs
    from hairlook.client.http import ClientError, HairlookClient
    from hairlook.contract import Job, JobDetail, JobEvent, JobStatus

EXIT_JOB_FAILED = 1
EXIT_REFUSED = 2
EXIT_UNREACHABLE = 3
EXIT_SERVER_ERROR = 4

_TOKEN_HINT = "pass --token or set HAIRLOOK_API_TOKEN"


def _err(msg: str) -> None:
    print(msg, file=sys.stderr)


class _BadArguments(Exception):
    pass


def _normalise_server(url: str) -> str:
    url = url.strip()
    if "://" not in url:
        url = "http://" + url
    scheme = url.split("://", 1)[0].lower()
    if scheme not in ("http", "https") or not url.split("://", 1)[1].strip("/"):
        raise _BadArguments(f"hairlook: {url!r} is not a service URL (http://HOST:PORT)")
    return url.rstrip("/")


def _client(args: argparse.Namespace) -> HairlookClient:
    from pydantic import ValidationError

    from hairlook.client.http import HairlookClient
    from hairlook.config import Settings

    server, token = args.server, args.token
    if server is None or token is None:
        try:
            settings = Settings()
        except ValidationError as e:
            raise _BadArguments(f"hairlook: the HAIRLOOK_* settings are invalid:\n{e}") from None
        server = server if server is not None else settings.server
        if token is None:
            tokens = settings.tokens()
            token = tokens[0] if tokens else None
    return HairlookClient(_normalise_server(server), token or None)


def _report(e: ClientError, server: str) -> int:
    """One message on stderr for a failed request; returns the exit code."""
    from hairlook.client.http import ApiError, Unreachable

    if isinstance(e, Unreachable):
        _err(f"hairlook: {e}")
        return EXIT_UNREACHABLE
    if isinstance(e, ApiError):
        if e.status == 401:
            need = "a valid API token" if "not valid" in e.detail else "an API token"
            _err(f"hairlook: the service at {server} needs {need} for this ({_TOKEN_HINT}): {e.detail}")
            return EXIT_REFUSED
        _err(f"hairlook: {e.detail}" + ("" if e.status in (404, 409, 422) else f" (HTTP {e.status})"))
        if e.errors and "; ".join(e.errors) != e.detail:
            for line in e.errors:
                _err(f"  {line}")
        return EXIT_REFUSED if 400 <= e.status < 500 else EXIT_SERVER_ERROR
    _err(f"hairlook: {e}")
    return EXIT_SERVER_ERROR


def _run(args: argparse.Namespace, body: Callable[[HairlookClient], int]) -> int:
    from hairlook.client.http import ClientError

    try:
        client = _client(args)
    except _BadArguments as e:
        _err(str(e))
        return EXIT_REFUSED
    with client:
        try:
            return body(client)
        except ClientError as e:
            return _report(e, client.server)


# ------------------------------------------------------------------------------------------------ submit
class _WaitBar:
    """A tqdm bar on stderr of a job's progress (percent), its status as the description."""

    def __init__(self, quiet: bool):
        self.quiet, self.bar = quiet, None

    def __call__(self, job: JobEvent | JobDetail) -> None:
        if self.quiet:
            return
        status = job.status.value
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=100, file=sys.stderr, dynamic_ncols=True, desc=f"{status:>9}",
                            bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}]")
        progress = 1.0 if status == "succeeded" else float(job.progress or 0.0)
        self.bar.n = round(min(max(progress, 0.0), 1.0) * 100, 1)
        self.bar.set_description_str(f"{status:>9}", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _safe_output(name: str, url: Any) -> bool:
    """An output the service lists is a plain file name and a path on the same service (never another host,
    which would receive the token)."""
    return (isinstance(url, str) and url.startswith("/") and not url.startswith("//") and bool(name)
            and name not in (".", "..") and "/" not in name and "\\" not in name and "\0" not in name)


def _download_outputs(client: HairlookClient, job: JobDetail, out: Path) -> int:
    outputs = job.outputs
    if not outputs:
        _err(f"hairlook: job {job.id} succeeded but the service lists no outputs")
        return EXIT_JOB_FAILED
    for name, url in outputs.items():
        if not _safe_output(name, url):
            _err(f"hairlook: skipping output {name!r}: not a file of this service")
            continue
        try:
            dest = client.download(url, out / name)
        except OSError as e:
            _err(f"hairlook: cannot write {out / name}: {e.strerror or e}")
            return EXIT_JOB_FAILED
        print(f"{name}: {dest}")
    return 0


def _finish(client: HairlookClient, job: JobDetail, out: str | None) -> int:
    status = job.status.value
    if status == "succeeded":
        folder = Path(out) if out else Path(job.id)
        return _download_outputs(client, job, folder)
    error = job.error
    if status == "failed":
        kind = f" ({job.error_kind})" if job.error_kind else ""
        _err(f"hairlook: job {job.id} failed{kind}: {error or 'no reason given'}")
    else:
        _err(f"hairlook: job {job.id} was canceled" + (f": {error}" if error else ""))
    return EXIT_JOB_FAILED


def cmd_submit(args: argparse.Namespace) -> int:
    try:
        body = Path(args.job).read_bytes()
    except OSError as e:
        _err(f"hairlook: cannot read {args.job}: {e.strerror or e}")
        return EXIT_REFUSED
    if args.out:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            _err(f"hairlook: {args.out} exists and is not a folder")
            return EXIT_REFUSED

    def run(client: HairlookClient) -> int:
        job, created = client.submit(body, priority=args.priority, tags=args.tag or (), requires=args.requires,
                                     time_limit_s=args.time_limit, max_attempts=args.max_attempts,
                                     idempotency_key=args.idempotency_key)
        print(job.id, flush=True)
        if not created:
            _err(f"hairlook: Idempotency-Key {args.idempotency_key!r} was used before: job {job.id} "
                 f"({job.status.value})")
        if not args.wait:
            return 0
        bar = _WaitBar(args.quiet)
        try:
            final = client.wait(job.id, bar)
        finally:
            bar.close()
        return _finish(client, final, args.out)

    return _run(args, run)


# ------------------------------------------------------------------------------------------------ jobs
def _when(text: Any) -> str:
    """An ISO time as 'YYYY-MM-DD HH:MM:SS' (UTC as the service gives it)."""
    if not isinstance(text, str) or not text:
        return ""
    return text.replace("T", " ")[:19]


def _one_line(text: Any, width: int = 60) -> str:
    if not text:
        return ""
    line = " ".join(str(text).split())
    return line if len(line) <= width else line[: width - 1] + "…"


def _json_of(job: Job | JobDetail) -> dict[str, Any]:
    """The job as the service sent it (the keys it has, none it lacks)."""
    return job.model_dump(mode="json", exclude_unset=True)


def format_jobs_table(jobs: list[Job]) -> str:
    cols = ("id", "status", "progress", "tags", "created", "device", "error")
    rows = [[j.id, j.status.value, f"{float(j.progress or 0.0) * 100:.0f}%", ",".join(j.tags),
             _when(j.created_at), str(j.device or ""), _one_line(j.error)] for j in jobs]
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


def cmd_jobs(args: argparse.Namespace) -> int:
    if args.limit < 0 or args.page_size < 1 or args.page_size > 500:
        _err("hairlook: --limit must be >= 0 (0: all) and --page-size in [1, 500]")
        return EXIT_REFUSED

    def run(client: HairlookClient) -> int:
        jobs = list(client.iter_jobs(status=args.status, tag=args.tag, batch=args.batch,
                                     limit=args.limit or None, page_size=args.page_size))
        if args.json:
            print(json.dumps([_json_of(j) for j in jobs], indent=1))
        elif not jobs:
            print("no jobs")
        else:
            print(format_jobs_table(jobs))
        return 0

    return _run(args, run)


# ------------------------------------------------------------------------------------------------ job show / cancel
_SHOW = ("id", "status", "progress", "priority", "tags", "batch_id", "requires", "attempts", "device", "worker",
         "created_at", "started_at", "finished_at", "time_limit_s", "error", "reused_from", "timings", "outputs")


def format_job(job: Job | JobDetail) -> str:
    lines = []
    for key in _SHOW:
        v = getattr(job, key)
        if key == "progress":
            v = f"{float(v or 0.0) * 100:.0f}%"
        elif key == "status":
            v = v.value + (" (cancel requested)" if v.value == "running" and job.cancel_requested else "")
        elif key == "attempts":
            v = f"{v} of {job.max_attempts}"
        elif key == "tags":
            v = ", ".join(v or ()) or None
        elif key.endswith("_at"):
            v = _when(v) or None
        elif key == "error" and v and job.error_kind:
            v = f"{v} ({job.error_kind})"
        elif key == "outputs":
            v = ", ".join(v or {}) or None
        elif key == "timings":
            seconds = v.get("seconds") if isinstance(v, dict) else None   # the rest: job show --json
            v = ", ".join(f"{k} {float(t):.2f} s" for k, t in seconds.items()
                          if isinstance(t, int | float)) if isinstance(seconds, dict) else None
        if v is None or v == "":
            continue
        lines.append(f"{key + ':':<14}{v}")
    return "\n".join(lines)


def cmd_job_show(args: argparse.Namespace) -> int:
    def run(client: HairlookClient) -> int:
        job = client.get_job(args.id)
        print(json.dumps(_json_of(job), indent=1) if args.json else format_job(job))
        return 0

    return _run(args, run)


def cmd_job_cancel(args: argparse.Namespace) -> int:
    def run(client: HairlookClient) -> int:
        job = client.cancel_job(args.id)
        status = job.status.value
        if status == "running" and job.cancel_requested:
            status = "running (cancel requested; the worker stops it)"
        print(f"{job.id}: {status}")
        return 0

    return _run(args, run)


# ------------------------------------------------------------------------------------------------ parsers
def _connection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", default=None, metavar="URL",
                   help="the service (default HAIRLOOK_SERVER, else http://127.0.0.1:8000)")
    p.add_argument("--token", default=None, metavar="T",
                   help="bearer token for writes (default: the first of HAIRLOOK_API_TOKEN)")


def _job_status(text: str) -> JobStatus:
    from hairlook.contract import JobStatus  # the service's statuses, loaded only when --status is given

    try:
        return JobStatus(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a job status; one of: "
                                         f"{', '.join(s.value for s in JobStatus)}") from None


def _positive_seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not a number of seconds > 0")
    return v


def add_client_parsers(sub: argparse._SubParsersAction, job_sub: argparse._SubParsersAction) -> None:
    """``submit`` and ``jobs`` on the top-level subcommands, ``show`` and ``cancel`` under ``job``."""
    s = sub.add_parser("submit", help="submit a job file to a running service (hairlook serve)")
    s.add_argument("job", help="the job file, sent as it is (POST /v1/jobs)")
    _connection_args(s)
    s.add_argument("--priority", type=int, default=None, metavar="N", help="higher runs first (default 0)")
    s.add_argument("--tag", action="append", default=None, metavar="T", help="a tag (repeatable)")
    s.add_argument("--requires", default=None, metavar="CAP", help="a capability the worker must offer")
    s.add_argument("--time-limit", type=_positive_seconds, default=None, metavar="S",
                   help="seconds one attempt may render")
    s.add_argument("--max-attempts", type=int, default=None, metavar="N",
                   help="attempts before the job fails (default 3)")
    s.add_argument("--idempotency-key", default=None, metavar="K",
                   help="a repeat with the same key and submission returns the first job")
    s.add_argument("--wait", action="store_true",
                   help="follow the job (progress bar), download its outputs; exit 1 when it fails or is canceled")
    s.add_argument("--out", default=None, metavar="DIR", help="with --wait: where the outputs go "
                                                              "(default ./<job id>/)")
    s.add_argument("--quiet", action="store_true", help="with --wait: no progress bar")
    s.set_defaults(func=cmd_submit)

    j = sub.add_parser("jobs", help="list the service's jobs, newest first")
    _connection_args(j)
    j.add_argument("--status", default=None, type=_job_status, metavar="STATUS",
                   help="only jobs in this status (one of the service's job statuses)")
    j.add_argument("--tag", default=None, metavar="T")
    j.add_argument("--batch", default=None, metavar="B", help="jobs of this batch")
    j.add_argument("--limit", type=int, default=50, metavar="N", help="at most N jobs (default 50; 0: all)")
    j.add_argument("--page-size", type=int, default=100, metavar="N",
                   help="jobs per request while following the cursor (default 100, at most 500)")
    j.add_argument("--json", action="store_true", help="print the jobs as a JSON list")
    j.set_defaults(func=cmd_jobs)

    sh = job_sub.add_parser("show", help="a job of a running service: status, progress, attempts, outputs")
    sh.add_argument("id")
    _connection_args(sh)
    sh.add_argument("--json", action="store_true", help="print the job as the service returns it (with the document)")
    sh.set_defaults(func=cmd_job_show)

    c = job_sub.add_parser("cancel", help="cancel a job of a running service (queued: at once; running: the "
                                          "worker stops it)")
    c.add_argument("id")
    _connection_args(c)
    c.set_defaults(func=cmd_job_cancel)
