"""``hairlook bench post RESULT.json --server URL``: send a benchmark result to the service's performance
dashboard (POST /v1/benchmarks), as CI does after ``hairlook bench table --out`` or ``hairlook trade``.

RESULT.json is any of: a BMF document ({benchmark: {measure: {value, lower_value, upper_value}}}); the full
result of ``hairlook bench table|scaling --out`` (its ``bmf``, device name and backend); or ``trade.json`` of
``hairlook trade`` (its rows as BMF plus each row's knobs, which a job's time budget applies). Commit and
branch default to CI's variables (GITHUB_SHA / GITHUB_HEAD_REF / GITHUB_REF_NAME, CI_COMMIT_SHA /
CI_COMMIT_REF_NAME), else to ``git rev-parse`` of the working directory. Measures that are not finite numbers
(a FLIP error without flip-evaluator is NaN) are left out with a note, since BMF values must be finite.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hairlook.quality.budget import infer_device_class


class PostError(ValueError):
    """An unusable result file or argument; the message says which."""


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def clean_bmf(bmf: dict, notes: list[str]) -> dict:
    """The BMF without non-finite values (a measure whose value is not finite is dropped, bounds likewise)."""
    out: dict[str, dict] = {}
    for bench, measures in bmf.items():
        if not isinstance(measures, dict):
            raise PostError(f"{bench}: not a BMF benchmark (an object of measures)")
        kept: dict[str, dict] = {}
        for name, m in measures.items():
            if not isinstance(m, dict) or "value" not in m:
                raise PostError(f"{bench}.{name}: not a BMF measure (an object with a value)")
            if not _finite(m["value"]):
                notes.append(f"{bench}.{name}: value {m['value']!r} is not finite, left out")
                continue
            kept[name] = {k: m[k] for k in ("value", "lower_value", "upper_value") if k in m and _finite(m[k])}
        if kept:
            out[bench] = kept
    return out


def result_payload(doc: Any) -> dict:
    """What a result file contributes to the post: results (BMF), and where known device, device_class,
    settings (trade knobs) and meta."""
    if not isinstance(doc, dict) or not doc:
        raise PostError("the result file must hold a JSON object (BMF, a bench --out result or trade.json)")
    if isinstance(doc.get("rows"), list) and isinstance(doc.get("summary"), dict):   # trade.json
        from hairlook.tools.trade import bmf as trade_bmf

        rows, summary = doc["rows"], doc["summary"]
        out: dict[str, Any] = {"results": trade_bmf(rows),
                               "settings": {f"trade/{r['setting']}": r["settings"] for r in rows},
                               "meta": {"kind": "trade", "source": summary.get("source"),
                                        "size": summary.get("size"), "seeds": summary.get("seeds"),
                                        "native_lss": summary.get("native_lss")}}
        if summary.get("device"):
            out["device"] = str(summary["device"])
        return out
    if isinstance(doc.get("bmf"), dict):                                             # bench --out
        out = {"results": doc["bmf"], "meta": {"kind": "bench", "scene": doc.get("scene"),
                                               "runs": doc.get("runs"), "modes": doc.get("modes")}}
        dev = doc.get("device")
        if isinstance(dev, dict):
            if dev.get("name"):
                out["device"] = str(dev["name"])
            if dev.get("backend"):
                out["device_class"] = str(dev["backend"])
        return out
    return {"results": doc}                                                          # plain BMF


def _git(*args: str) -> str | None:
    try:
        p = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return p.stdout.strip() or None if p.returncode == 0 else None


def default_commit() -> str | None:
    return os.environ.get("GITHUB_SHA") or os.environ.get("CI_COMMIT_SHA") or _git("rev-parse", "HEAD")


def default_branch() -> str | None:
    for k in ("GITHUB_HEAD_REF", "GITHUB_REF_NAME", "CI_COMMIT_REF_NAME"):
        if os.environ.get(k):
            return os.environ[k]
    b = _git("rev-parse", "--abbrev-ref", "HEAD")
    return None if b in (None, "HEAD") else b


def build_post(doc: Any, *, commit: str | None, branch: str | None, device: str | None = None,
               device_class: str | None = None, time: str | None = None,
               notes: list[str] | None = None) -> dict:
    """The POST /v1/benchmarks body of a result document and its provenance."""
    notes = notes if notes is not None else []
    part = result_payload(doc)
    body: dict[str, Any] = {"commit": commit, "branch": branch, "device": device or part.get("device"),
                            "time": time or datetime.now(UTC).isoformat(),
                            "results": clean_bmf(part["results"], notes)}
    for name, v in (("commit", commit), ("branch", branch), ("device", body["device"])):
        if not v:
            raise PostError(f"--{name} is needed (it could not be read from the result file, CI or git)")
    cls = device_class or part.get("device_class") or infer_device_class(body["device"])
    if cls:
        body["device_class"] = cls
    if part.get("settings"):
        body["settings"] = {k: v for k, v in part["settings"].items() if k in body["results"]}
    if part.get("meta"):
        body["meta"] = part["meta"]
    return body


# ------------------------------------------------------------------------------------------------ CLI
def add_post_parser(bsub) -> None:
    p = bsub.add_parser("post", help="send a result (BMF, bench --out JSON or trade.json) to the dashboard")
    p.add_argument("result", type=Path, help="the result file")
    p.add_argument("--server", default=os.environ.get("HAIRLOOK_SERVER", "http://127.0.0.1:8000"),
                   help="the service's base URL (default $HAIRLOOK_SERVER or http://127.0.0.1:8000)")
    p.add_argument("--commit", default=None, help="default: CI's variable, else git rev-parse HEAD")
    p.add_argument("--branch", default=None, help="default: CI's variable, else the checked-out branch")
    p.add_argument("--device", default=None, help="the device name (default: the result file's)")
    p.add_argument("--device-class", default=None,
                   help="hairpt's backend: lavapipe, nvidia, ... (default: the file's, else inferred)")
    p.add_argument("--time", default=None, help="when it was measured, ISO 8601 with a zone (default: now)")
    p.add_argument("--token", default=None, help="bearer token (default: $HAIRLOOK_API_TOKEN)")
    p.set_defaults(func=_cmd_post)


def _cmd_post(args) -> int:
    import httpx

    try:
        doc = json.loads(args.result.read_text())
    except (OSError, ValueError) as e:
        print(f"hairlook bench post: cannot read {args.result}: {e}", file=sys.stderr)
        return 2
    notes: list[str] = []
    try:
        body = build_post(doc, commit=args.commit or default_commit(), branch=args.branch or default_branch(),
                          device=args.device, device_class=args.device_class, time=args.time, notes=notes)
    except PostError as e:
        print(f"hairlook bench post: {args.result}: {e}", file=sys.stderr)
        return 2
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    token = args.token or (os.environ.get("HAIRLOOK_API_TOKEN") or "").split(",")[0].strip()
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        r = httpx.post(args.server.rstrip("/") + "/v1/benchmarks", json=body, headers=headers, timeout=60.0)
    except httpx.HTTPError as e:
        print(f"hairlook bench post: {args.server}: {e}", file=sys.stderr)
        return 1
    if r.status_code != 201:
        try:
            detail = r.json()
        except ValueError:
            detail = r.text
        print(f"hairlook bench post: HTTP {r.status_code}: {json.dumps(detail)}", file=sys.stderr)
        return 1
    run = r.json()
    print(json.dumps({"id": run["id"], "device": run["device"], "device_class": run["device_class"],
                      "branch": run["branch"], "commit": run["commit"],
                      "dashboard": args.server.rstrip("/") + "/dashboard"}))
    return 0
