"""``hairlook wedge``: render every combination of a few job settings and lay the results out as a contact sheet.

``hairlook wedge JOB --set material.model=chiang,far_field --set render.max_bounces=0,1,2,4,8,16 --out DIR``

* each ``--set PATH=V1,V2,...`` is one axis of the wedge, with the semantics of hairlook.batches.wedge (dotted
  paths into the job, ``*`` for every element, ``material.`` for every groom, JSON values); the combinations are
  counted, then every one is validated through the job schema before anything renders (an error names the
  combination and the field), one at a time: a combination's job is built again when it renders instead of all
  of them being held;
* renders go to ``DIR/NNN_<label>/`` (render.exr, metrics.json, render.png); ``DIR/contact_sheet.png`` has one
  labelled cell per render (columns: the last ``--set``, rows: the product of the others; cells shrink to
  hairlook.batches.sheets.SHEET_PIXELS together, CELL_PIXELS each) and ``DIR/wedge.json`` maps every combination
  to its EXR, wall time and metrics.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from hairlook.batches.sheets import cell_pixels, thumbnail
from hairlook.batches.wedge import (
    WedgeError,
    iter_combinations,
    label_of,
    parse_set,
    slug_of,
    validate_combinations,
)
from hairlook.images.contact_sheet import contact_sheet
from hairlook.images.io import tonemap_preview
from hairlook.renderer import RenderFailed, render_job, require_hairpt
from hairlook.schema.job import read_job_json, validate_job


def run_wedge(job_path: str | Path, sets: list[str], out_dir: str | Path, device: int | str | None = None,
              exposure: float = 0.0, quiet: bool = False, hairpt: str | None = None) -> dict[str, Any]:
    """Validate every combination, render each through render_job, write the contact sheet and wedge.json;
    returns wedge.json's content. Raises WedgeError / JobError / AssetError for bad input, RendererNotFound, and
    RenderFailed (its message naming the combination) when a render fails."""
    job_path = Path(job_path)
    base = read_job_json(job_path)                      # bounded, strict JSON (JobError naming the file)
    validate_job(base, str(job_path))                   # the base job itself must be valid
    axes = [parse_set(s) for s in sets]
    if not axes:
        raise WedgeError("a wedge needs at least one --set PATH=V1,V2,...")
    paths = [a.path for a in axes]
    if len(set(paths)) != len(paths):
        raise WedgeError(f"a path is set twice: {paths}")
    n_combos = validate_combinations(base, axes, str(job_path))   # counted first, then validated one by one
    exe = hairpt or require_hairpt()

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renders, cells = [], []
    for i, (chosen, data) in enumerate(iter_combinations(base, axes, str(job_path), validate=False)):
        d = out / f"{i:03d}_{slug_of(chosen)}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "job.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        if not quiet:
            print(f"[{i + 1}/{n_combos}] {label_of(chosen)}", flush=True)
        t0 = time.perf_counter()
        try:
            # relative paths resolve against the base job
            r = render_job(validate_job(data, str(job_path)), d, job_path=job_path, device=device,
                           exposure=exposure, exe=exe)
        except RenderFailed as e:
            raise RenderFailed(e.kind, f"wedge render {label_of(chosen)} failed: {e}", exit_code=e.exit_code,
                               seconds=e.seconds, stderr=e.stderr) from e
        secs = time.perf_counter() - t0
        png = r.denoised_preview or r.preview
        img = thumbnail(tonemap_preview(r.beauty(), exposure), cell_pixels(n_combos))
        cells.append((label_of(chosen, "\n"), img))
        renders.append({"index": i, "settings": chosen, "label": label_of(chosen), "dir": str(d),
                        "exr": str(r.exr), "png": str(png), "seconds": secs,
                        "denoised": r.denoise is not None,
                        "metrics": {k: r.metrics.get(k) for k in ("device", "geometry_mode", "timings_ms",
                                                                   "memory_bytes", "counts", "render")}})
    cols = len(axes[-1].values)
    sheet = contact_sheet(cells, cols, out / "contact_sheet.png", title=f"{job_path.name}: " + " x ".join(
        f"{a.path} ({len(a.values)})" for a in axes))
    result = {"job": str(job_path.resolve()), "axes": [{"path": a.path, "values": a.values} for a in axes],
              "grid": {"rows": n_combos // cols, "cols": cols}, "contact_sheet": str(sheet),
              "renders": renders}
    (out / "wedge.json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return result
