"""Wedges: render every combination of a few job settings and lay the results out as a contact sheet.

``hairlook wedge JOB --set material.model=chiang,far_field --set render.max_bounces=0,1,2,4,8,16 --out DIR``

* each ``--set PATH=V1,V2,...`` names a dotted path into the job (``render.spp``, ``scene.grooms.0.source``,
  ``scene.lights.0.irradiance``); integers index lists and ``*`` means every element; a path starting with
  ``material.`` applies to every groom (``scene.grooms.*.material.``). Values are JSON where they parse
  (``0.5``, ``true``, ``[1, 0.8, 0.6]``, ``null``), else strings; commas inside brackets or quotes do not split;
* every combination is validated through the job schema before anything renders (an error names the
  combination and the field);
* renders go to ``DIR/NNN_<label>/`` (render.exr, metrics.json, render.png); ``DIR/contact_sheet.png`` has one
  labelled cell per render (columns: the last ``--set``, rows: the product of the others) and ``DIR/wedge.json``
  maps every combination to its EXR, wall time and metrics.
"""

from __future__ import annotations

import copy
import itertools
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import RendererNotFound
from .job import JobError, validate_job

MATERIAL_ALIAS = ("scene", "grooms", "*", "material")


class WedgeError(ValueError):
    """A --set argument or a combination is unusable."""


@dataclass
class WedgeAxis:
    path: str
    values: list[Any]


# ------------------------------------------------------------------------------------------------ parsing
def split_values(text: str) -> list[str]:
    """Split on commas that are not inside [], {}, () or quotes."""
    out, cur, depth, quote = [], [], 0, None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return [s.strip() for s in out]


def parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        if len(text) >= 2 and text[0] == text[-1] == "'":
            return text[1:-1]
        return text


def parse_set(arg: str) -> WedgeAxis:
    if "=" not in arg:
        raise WedgeError(f"--set {arg!r}: expected PATH=V1,V2,...")
    path, _, vals = arg.partition("=")
    path = path.strip()
    if not path or any(not p for p in path.split(".")):
        raise WedgeError(f"--set {arg!r}: empty path component")
    values = [parse_value(v) for v in split_values(vals)]
    if not values or any(v == "" for v in values):
        raise WedgeError(f"--set {arg!r}: empty value")
    return WedgeAxis(path, values)


def path_parts(path: str) -> list[str]:
    parts = path.split(".")
    if parts[0] == "material":
        parts = [*MATERIAL_ALIAS, *parts[1:]]
    return parts


def set_path(data: dict, path: str, value: Any) -> None:
    """Set ``value`` at the dotted ``path`` of the job dict (creating missing objects; '*' = every element)."""

    def rec(node: Any, parts: list[str], where: str) -> None:
        key, rest = parts[0], parts[1:]
        if isinstance(node, list):
            if key == "*":
                targets = range(len(node))
            elif re.fullmatch(r"\d+", key):
                if int(key) >= len(node):
                    raise WedgeError(f"{path}: {where} has {len(node)} element(s), no index {key}")
                targets = [int(key)]
            else:
                raise WedgeError(f"{path}: {where} is a list; use an index or '*', not {key!r}")
            for i in targets:
                if rest:
                    if not isinstance(node[i], dict | list):
                        raise WedgeError(f"{path}: {where}.{i} is not an object")
                    rec(node[i], rest, f"{where}.{i}")
                else:
                    node[i] = copy.deepcopy(value)
            return
        if not isinstance(node, dict):
            raise WedgeError(f"{path}: {where} is not an object")
        if not rest:
            node[key] = copy.deepcopy(value)
            return
        if key not in node or node[key] is None:
            if rest[0] == "*" or re.fullmatch(r"\d+", rest[0]):
                raise WedgeError(f"{path}: {where}.{key} is not in the job (a list to index must exist)")
            node[key] = {}
        rec(node[key], rest, f"{where}.{key}" if where else key)

    rec(data, path_parts(path), "")


def _short(path: str) -> str:
    return path.split(".")[-1]


def _fmt(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def label_of(settings: dict[str, Any], sep: str = " ") -> str:
    return sep.join(f"{_short(k)}={_fmt(v)}" for k, v in settings.items())


def _slug(settings: dict[str, Any]) -> str:
    s = "_".join(f"{_short(k)}-{_fmt(v)}" for k, v in settings.items())
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", s)[:80].strip("_")


def combinations(job_data: dict, axes: list[WedgeAxis], source: str | None = None) -> list[tuple[dict, dict]]:
    """(settings, job dict) for every combination, each validated through the schema (JobError otherwise)."""
    out = []
    for combo in itertools.product(*[a.values for a in axes]):
        settings = {a.path: v for a, v in zip(axes, combo, strict=True)}
        data = copy.deepcopy(job_data)
        for p, v in settings.items():
            set_path(data, p, v)
        try:
            validate_job(data, source)
        except JobError as e:
            raise JobError([f"[wedge {label_of(settings)}] {line}" for line in e.errors], source) from None
        out.append((settings, data))
    return out


# ------------------------------------------------------------------------------------------------ contact sheet
LINE_HEIGHT = 14


def _label_band(text: str, width: int, height: int) -> np.ndarray:
    """float[height, width, 3] dark band with white text, one line per '\n' (OpenImageIO render_text; blank if
    it is unavailable, e.g. without a font)."""
    band = np.full((height, width, 3), 0.08, np.float32)
    try:
        import OpenImageIO as oiio

        buf = oiio.ImageBuf(oiio.ImageSpec(width, height, 3, "float"))
        oiio.ImageBufAlgo.fill(buf, (0.08, 0.08, 0.08))
        ok = True
        for k, line in enumerate(text.split("\n")):
            ok = ok and oiio.ImageBufAlgo.render_text(buf, 3, (k + 1) * LINE_HEIGHT - 3, line, 12, "",
                                                      (1.0, 1.0, 1.0))
        if ok:
            band = np.asarray(buf.get_pixels(oiio.FLOAT), np.float32).reshape(height, width, 3)
    except Exception:  # noqa: BLE001 - labels are a nicety; the sheet is still written without them
        pass
    return band


def contact_sheet(cells: list[tuple[str, np.ndarray]], cols: int, out_path: str | Path, pad: int = 4,
                  title: str | None = None) -> Path:
    """Write a PNG grid of uint8[H, W, 3] images with a label above each (row-major, ``cols`` per row; a label
    may have several lines separated by '\n')."""
    from .images import write_png

    h = max(img.shape[0] for _, img in cells)
    w = max(img.shape[1] for _, img in cells)
    w_cell = max(w, 96)
    rows = (len(cells) + cols - 1) // cols
    label_height = LINE_HEIGHT * max(label.count("\n") + 1 for label, _ in cells) + 2
    top = LINE_HEIGHT + 2 + pad if title else 0
    sheet_w = cols * (w_cell + pad) + pad
    sheet_h = top + rows * (h + label_height + pad) + pad
    sheet = np.full((sheet_h, sheet_w, 3), 20, np.uint8)
    if title:
        band = _label_band(title, sheet_w - 2 * pad, LINE_HEIGHT + 2)
        sheet[pad:pad + LINE_HEIGHT + 2, pad:sheet_w - pad] = np.round(np.clip(band, 0, 1) * 255).astype(np.uint8)
    for i, (label, img) in enumerate(cells):
        r, c = divmod(i, cols)
        y = top + pad + r * (h + label_height + pad)
        x = pad + c * (w_cell + pad)
        band = _label_band(label, w_cell, label_height)
        sheet[y:y + label_height, x:x + w_cell] = np.round(np.clip(band, 0, 1) * 255).astype(np.uint8)
        sheet[y + label_height:y + label_height + img.shape[0], x:x + img.shape[1]] = img
    write_png(out_path, sheet)
    return Path(out_path)


# ------------------------------------------------------------------------------------------------ running
def run_wedge(job_path: str | Path, sets: list[str], out_dir: str | Path, device: int | None = None,
              exposure: float = 0.0, quiet: bool = False, hairpt: str | None = None) -> dict[str, Any]:
    """Validate every combination, render each, write the contact sheet and wedge.json; returns wedge.json's
    content. Raises WedgeError / JobError for bad input, RuntimeError when a render fails."""
    from .cli import find_hairpt, run_renderer
    from .images import read_beauty, tonemap_preview, write_png
    from .job import load_job
    from .prepare import prepare_job

    job_path = Path(job_path)
    load_job(job_path)                                  # the base job itself must be valid
    base = json.loads(job_path.read_text(encoding="utf-8"))
    axes = [parse_set(s) for s in sets]
    if not axes:
        raise WedgeError("a wedge needs at least one --set PATH=V1,V2,...")
    paths = [a.path for a in axes]
    if len(set(paths)) != len(paths):
        raise WedgeError(f"a path is set twice: {paths}")
    combos = combinations(base, axes, str(job_path))
    exe = hairpt or find_hairpt()
    if exe is None:
        raise RendererNotFound()

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renders, cells = [], []
    for i, (settings, data) in enumerate(combos):
        d = out / f"{i:03d}_{_slug(settings)}"
        job = validate_job(data, str(job_path))
        scene = prepare_job(job, job_path, d / "prepared")   # relative paths resolve against the base job
        (d / "job.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        cmd = [exe, "render", str(scene), "--out", str(d)]
        if device is not None:
            cmd += ["--device", str(device)]
        if not quiet:
            print(f"[{i + 1}/{len(combos)}] {label_of(settings)}", flush=True)
        t0 = time.perf_counter()
        rc, done, stderr, _ = run_renderer(cmd, quiet=True)
        secs = time.perf_counter() - t0
        if rc != 0:
            raise RuntimeError(f"wedge render {label_of(settings)} failed ({rc}): {stderr.strip()}")
        exr = Path(done["exr"]) if done and done.get("exr") else d / "render.exr"
        mpath = Path(done["metrics"]) if done and done.get("metrics") else d / "metrics.json"
        metrics = json.loads(mpath.read_text(encoding="utf-8")) if mpath.is_file() else {}
        img = tonemap_preview(read_beauty(exr), exposure)
        write_png(d / "render.png", img)
        cells.append((label_of(settings, "\n"), img))
        renders.append({"index": i, "settings": settings, "label": label_of(settings), "dir": str(d),
                        "exr": str(exr), "png": str(d / "render.png"), "seconds": secs,
                        "metrics": {k: metrics.get(k) for k in ("device", "geometry_mode", "timings_ms",
                                                                 "memory_bytes", "counts", "render")}})
    cols = len(axes[-1].values)
    sheet = contact_sheet(cells, cols, out / "contact_sheet.png", title=f"{job_path.name}: " + " x ".join(
        f"{a.path} ({len(a.values)})" for a in axes))
    result = {"job": str(job_path.resolve()), "axes": [{"path": a.path, "values": a.values} for a in axes],
              "grid": {"rows": len(combos) // cols, "cols": cols}, "contact_sheet": str(sheet),
              "renders": renders}
    (out / "wedge.json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return result
