"""The /v1 endpoints behind the artist page: the job schema, a job's AOVs, tonemapped previews of any AOV at any
exposure, and the A/B difference of two jobs.

* ``GET /v1/schema/job``: the job JSON Schema (what ``hairlook job schema`` prints; api/job.schema.json).
* ``GET /v1/jobs/{id}/aovs``: the EXR's size, channels and the views it supports (``beauty``, ``denoised``,
  ``albedo``, ``specular_albedo``, ``normal``, ``depth``, ``roughness``, ``ids``, ``model_ids``, ``alpha``).
* ``GET /v1/jobs/{id}/preview?aov=beauty&exposure=0``: one view as an 8-bit PNG. Colour views (beauty, denoised,
  albedo, specular_albedo) are scaled by 2^exposure and sRGB-encoded (``hairlook.images.io.tonemap_preview``);
  normals map [-1, 1] to [0, 1]; depth is grey from near (white) to far (dark) over the pixels that hit something;
  ids are a stable colour per id (black where no hair is seen first); roughness and alpha are grey.
* ``GET /v1/compare.png?a=ID&b=ID&mode=diff|heat``: |A - B| of one view (linear values, times 2^exposure and
  ``gain``, sRGB), or ``heat``: the per-pixel largest difference as a false-colour ramp; ``GET /v1/compare``: the
  same difference as numbers (RMSE, mean and max absolute difference, PSNR of the previews).

A job that has not succeeded is 409, an unknown job 404, a view its EXR lacks 404 (naming what it has), two
renders of different sizes 422. The EXR is read with OpenImageIO, at most a few recent ones kept in memory.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import anyio
import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response

from hairlook.api.deps import Invalid, StrictJSONRoute, get_store
from hairlook.contract import AovName, Comparison, JobAovs, JobSchemaDocument
from hairlook.images.io import linear_to_srgb, read_exr, tonemap_preview, write_png
from hairlook.schema.job import job_json_schema
from hairlook.store import JobStatus

router = APIRouter(route_class=StrictJSONRoute)

View = AovName   # the views, as the contract names them (the aovs answer and the query parameters)
# view -> (channels in the EXR, whether exposure applies)
VIEWS: dict[str, tuple[tuple[str, ...], bool]] = {
    "beauty": (("R", "G", "B"), True),
    "denoised": (("denoised.R", "denoised.G", "denoised.B"), True),
    "albedo": (("albedo.R", "albedo.G", "albedo.B"), True),
    "specular_albedo": (("specular_albedo.R", "specular_albedo.G", "specular_albedo.B"), True),
    "normal": (("N.X", "N.Y", "N.Z"), False),
    "depth": (("Z",), False),
    "roughness": (("roughness.Y",), False),
    "ids": (("hair.primitive_id",), False),
    "model_ids": (("hair.model_id",), False),
    "alpha": (("A",), False),
}
assert tuple(VIEWS) == get_args(View), "VIEWS and hairlook.contract.AovName name the same views"
NO_HIT_DEPTH = 1.0e9          # hairpt writes 1e10 where the camera ray hits nothing
CACHE_ENTRIES = 8
CACHE_BYTES = 256 << 20

_PNG = {200: {"content": {"image/png": {}}, "description": "an 8-bit sRGB PNG"}}
_EXPOSURE = Query(ge=-20.0, le=20.0, allow_inf_nan=False,
                  description="stops: colour views are scaled by 2^exposure before the sRGB transfer")


# ------------------------------------------------------------------------------------------------ EXR cache
class _Channels:
    def __init__(self, names: list[str], pixels: np.ndarray):
        self.names = names
        self.pixels = pixels           # float32 [H, W, C]
        self.height, self.width = pixels.shape[:2]

    def has(self, view: str) -> bool:
        return all(c in self.names for c in VIEWS[view][0])

    def views(self) -> list[str]:
        return [v for v in VIEWS if self.has(v)]

    def get(self, view: str) -> np.ndarray:
        idx = [self.names.index(c) for c in VIEWS[view][0]]
        return self.pixels[..., idx]


log = logging.getLogger("hairlook.api")
_cache: OrderedDict[tuple[str, int, int], _Channels] = OrderedDict()
_cache_lock = threading.Lock()


def _read_exr(path: Path) -> _Channels:
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    try:
        spec, pixels = read_exr(path)
    except OSError:   # a result the worker published; its path stays on the service
        log.exception("job output %s cannot be read", path)
        raise HTTPException(500, "the job's render.exr cannot be read") from None
    entry = _Channels(list(spec.channelnames), pixels)
    with _cache_lock:
        _cache[key] = entry
        while len(_cache) > CACHE_ENTRIES or (len(_cache) > 1 and
                                              sum(c.pixels.nbytes for c in _cache.values()) > CACHE_BYTES):
            _cache.popitem(last=False)
    return entry


def _job_exr(request: Request, job_id: str, role: str = "") -> tuple[Any, Path]:
    store = get_store(request)
    rec = store.get(job_id)   # NotFound -> 404 (the app's handler)
    who = f"job {role + ' ' if role else ''}{job_id}"
    if rec.status is not JobStatus.succeeded or not rec.result_dir:
        raise HTTPException(409, f"{who} is {rec.status.value}; its images exist once it has succeeded")
    path = Path(rec.result_dir) / "render.exr"
    if not path.is_file():
        raise HTTPException(404, f"{who} has no render.exr (written by a renderer built without OpenImageIO?)")
    return rec, path


def _view_of(ch: _Channels, view: str, who: str) -> np.ndarray:
    if not ch.has(view):
        hint = " (the job did not ask for render.denoise)" if view == "denoised" else \
            " (not in the job's render.aovs)" if view not in ("beauty", "alpha") else ""
        raise HTTPException(404, f"{who} has no {view!r} view{hint}; its EXR has: {', '.join(ch.views())}")
    return ch.get(view)


# ------------------------------------------------------------------------------------------------ views
def _id_colours(ids: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3]: a stable colour per integer id (a 32-bit integer hash), black for -1 (no hair)."""
    valid = np.isfinite(ids) & (ids >= 0)
    k = np.where(valid, ids, 0).astype(np.int64).astype(np.uint32)
    h = k * np.uint32(0x9E3779B1)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x85EBCA77)
    h ^= h >> np.uint32(13)
    rgb = np.stack([(h >> np.uint32(s)) & np.uint32(0xFF) for s in (0, 8, 16)], axis=-1).astype(np.float32)
    rgb = 64.0 + rgb * (191.0 / 255.0)   # never black, so 'no hair' stays distinct
    return np.where(valid[..., None], rgb, 0.0).astype(np.uint8)


def _grey(v: np.ndarray) -> np.ndarray:
    g = np.round(np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def render_view(ch: _Channels, view: str, exposure: float, who: str = "the job") -> np.ndarray:
    """uint8 [H, W, 3] display image of one view."""
    data = _view_of(ch, view, who)
    if VIEWS[view][1]:
        return tonemap_preview(data, exposure)
    if view == "normal":
        seen = np.any(data != 0.0, axis=-1, keepdims=True)
        n = np.where(seen, np.clip(np.nan_to_num(data) * 0.5 + 0.5, 0.0, 1.0), 0.0)
        return np.round(n * 255.0).astype(np.uint8)
    if view == "depth":
        z = data[..., 0]
        hit = np.isfinite(z) & (z < NO_HIT_DEPTH)
        if not hit.any():
            return np.zeros((*z.shape, 3), np.uint8)
        near, far = float(z[hit].min()), float(z[hit].max())
        t = (z - near) / (far - near) if far > near else np.zeros_like(z)
        return _grey(np.where(hit, 1.0 - 0.85 * t, 0.0))
    if view in ("ids", "model_ids"):
        return _id_colours(data[..., 0])
    return _grey(data[..., 0])


def png_bytes(img8: np.ndarray) -> bytes:
    """PNG of uint8 [H, W, 3] through the project's image writer."""
    with tempfile.TemporaryDirectory(prefix="hairlook-preview-") as tmp:
        path = Path(tmp) / "view.png"
        write_png(path, np.ascontiguousarray(img8))
        return path.read_bytes()


def _png(img8: np.ndarray, headers: dict[str, str] | None = None) -> Response:
    return Response(png_bytes(img8), media_type="image/png",
                    headers={"Cache-Control": "private, max-age=300", **(headers or {})})


# ------------------------------------------------------------------------------------------------ routes
@router.get("/v1/schema/job", tags=["schema"], response_model=JobSchemaDocument)
async def get_job_schema() -> dict[str, Any]:
    """The job document's JSON Schema (api/job.schema.json): fields, defaults, ranges, enums, descriptions."""
    return job_json_schema()


@router.get("/v1/jobs/{job_id}/aovs", tags=["previews"], response_model=JobAovs, response_model_exclude_unset=True,
            responses={404: {"description": "no such job, or it has no render.exr"},
                       409: {"description": "the job has not succeeded"}})
async def get_job_aovs(request: Request, job_id: str) -> dict[str, Any]:
    """The render's size, EXR channels and the preview views it supports (with their preview URLs)."""

    def read() -> dict[str, Any]:
        _, path = _job_exr(request, job_id)
        ch = _read_exr(path)
        return {"job_id": job_id, "width": ch.width, "height": ch.height, "channels": ch.names,
                "aovs": [{"name": v, "channels": list(VIEWS[v][0]), "exposure": VIEWS[v][1],
                          "url": f"/v1/jobs/{job_id}/preview?aov={v}"} for v in ch.views()]}

    return await anyio.to_thread.run_sync(read)


@router.get("/v1/jobs/{job_id}/preview", tags=["previews"], response_class=Response,
            responses={**_PNG, 404: {"description": "no such job, or its EXR has no such view (the reason lists "
                                                    "the views it has)"},
                       409: {"description": "the job has not succeeded"},
                       422: {"description": "an unknown view or an exposure outside [-20, 20]"}})
async def get_job_preview(
    request: Request, job_id: str,
    aov: Annotated[View, Query(description="which view of the EXR")] = "beauty",
    exposure: Annotated[float, _EXPOSURE] = 0.0,
) -> Response:
    """One view of the job's render.exr, tonemapped at ``exposure`` (stops), as PNG."""

    def make() -> Response:
        _, path = _job_exr(request, job_id)
        img = render_view(_read_exr(path), aov, exposure, f"job {job_id}")
        return _png(img)

    return await anyio.to_thread.run_sync(make)


def _difference(request: Request, a: str, b: str, aov: str, exposure: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear (A, B) of one view, colour views scaled by 2^exposure; 4xx when they cannot be compared."""
    _, path_a = _job_exr(request, a, "A")
    _, path_b = _job_exr(request, b, "B")
    ca, cb = _read_exr(path_a), _read_exr(path_b)
    if (ca.width, ca.height) != (cb.width, cb.height):
        raise Invalid(f"job A {a} is {ca.width}x{ca.height} and job B {b} is {cb.width}x{cb.height}: "
                                 f"only renders of the same size can be compared")
    va = _view_of(ca, aov, f"job A {a}").astype(np.float64)
    vb = _view_of(cb, aov, f"job B {b}").astype(np.float64)
    if aov in ("ids", "model_ids"):   # ids are labels: a pixel differs or it does not
        d = (va != vb).astype(np.float64)
        return d, np.zeros_like(d)
    if aov == "depth":   # 'no hit' (1e10) compares as equal to itself and as 1 unit from any hit
        va = np.where(va < NO_HIT_DEPTH, va, -1.0)
        vb = np.where(vb < NO_HIT_DEPTH, vb, -1.0)
    scale = 2.0 ** exposure if VIEWS[aov][1] else 1.0
    return np.nan_to_num(va * scale), np.nan_to_num(vb * scale)


def _heat(x: np.ndarray) -> np.ndarray:
    """float [H, W] in [0, 1] -> uint8 [H, W, 3]: black, blue, red, yellow, white."""
    stops = np.array([[0, 0, 0], [0.1, 0.15, 0.8], [0.9, 0.1, 0.1], [1.0, 0.85, 0.1], [1, 1, 1]], np.float64)
    t = np.clip(x, 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(t.astype(np.int64), len(stops) - 2)
    f = (t - i)[..., None]
    return np.round((stops[i] * (1 - f) + stops[i + 1] * f) * 255.0).astype(np.uint8)


def compare_stats(va: np.ndarray, vb: np.ndarray) -> dict[str, Any]:
    diff = np.abs(va - vb)
    mse_display = float(np.mean((linear_to_srgb(va) - linear_to_srgb(vb)) ** 2))
    return {"rmse": float(np.sqrt(np.mean(diff ** 2))), "mean_abs": float(diff.mean()),
            "max_abs": float(diff.max()) if diff.size else 0.0,
            "differing_pixels": float(np.mean(np.max(diff.reshape(*diff.shape[:2], -1), axis=-1) > 1e-3)),
            "psnr_db": None if mse_display == 0.0 else round(10.0 * math.log10(1.0 / mse_display), 3)}


_COMPARE_ERRORS = {404: {"description": "no such job, or one has no render.exr or not that view"},
                   409: {"description": "a job has not succeeded"},
                   422: {"description": "the two renders differ in size, or a bad parameter"}}
_A = Query(min_length=1, max_length=64, description="job A (the reference)")
_B = Query(min_length=1, max_length=64, description="job B")
_AOV = Query(description="which view of both EXRs")


@router.get("/v1/compare.png", tags=["previews"], response_class=Response, responses={**_PNG, **_COMPARE_ERRORS})
async def get_compare_png(
    request: Request,
    a: Annotated[str, _A], b: Annotated[str, _B],
    mode: Annotated[Literal["diff", "heat"], Query(description="diff: |A - B| x gain, sRGB; heat: the largest "
                                                               "channel difference x gain as a false-colour "
                                                               "ramp")] = "diff",
    aov: Annotated[View, _AOV] = "beauty",
    exposure: Annotated[float, _EXPOSURE] = 0.0,
    gain: Annotated[float, Query(gt=0.0, le=1.0e4, allow_inf_nan=False,
                                 description="multiplies the difference before display")] = 1.0,
) -> Response:
    """The difference image of two jobs' renders (same size), with its RMSE and max in X-Compare-* headers."""

    def make() -> Response:
        va, vb = _difference(request, a, b, aov, exposure)
        diff = np.abs(va - vb) * gain
        if mode == "heat":
            img = _heat(np.max(diff, axis=-1))
        elif diff.shape[-1] == 1:
            img = _grey(linear_to_srgb(diff[..., 0]))
        else:
            img = np.round(linear_to_srgb(diff) * 255.0).astype(np.uint8)
        stats = compare_stats(va, vb)
        return _png(img, {"X-Compare-RMSE": f"{stats['rmse']:.6g}", "X-Compare-Max": f"{stats['max_abs']:.6g}"})

    return await anyio.to_thread.run_sync(make)


@router.get("/v1/compare", tags=["previews"], response_model=Comparison, response_model_exclude_unset=True,
            responses=_COMPARE_ERRORS)
async def get_compare(
    request: Request,
    a: Annotated[str, _A], b: Annotated[str, _B],
    aov: Annotated[View, _AOV] = "beauty",
    exposure: Annotated[float, _EXPOSURE] = 0.0,
) -> dict[str, Any]:
    """The difference of two jobs' renders as numbers: RMSE, mean and max absolute difference (linear values of
    the view, colour views at 2^exposure), the fraction of pixels differing by more than 1e-3, and the PSNR (dB)
    of the sRGB previews (null when they are identical)."""

    def make() -> dict[str, Any]:
        va, vb = _difference(request, a, b, aov, exposure)
        return {"a": a, "b": b, "aov": aov, "exposure": exposure, "width": va.shape[1], "height": va.shape[0],
                **compare_stats(va, vb)}

    return await anyio.to_thread.run_sync(make)
