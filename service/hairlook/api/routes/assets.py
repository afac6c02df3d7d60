"""/v1/assets: upload grooms and meshes (.hair, .usd/.usda/.usdc/.usdz, .obj), list them, read one.

An upload is one multipart/form-data part named ``file``. It is streamed to a temporary file in
``<data_dir>/assets`` (refused with 413 as soon as it passes ``max_upload_bytes``), hashed on the way (SHA-256: the
asset's id), validated by the loaders a render uses (a bad file is 422 with the loader's one-line AssetError and
nothing is kept) and kept as ``<data_dir>/assets/<id><ext>``. The same bytes uploaded again return the first asset
(200 instead of 201). USD is opened in a child process, so a corrupt file that crashes usd-core costs that
process only.

Jobs name an upload as ``asset:ID[?query]`` in a groom or mesh ``source``; submission
(``hairlook.api.submission.rewrite_asset_sources``) turns it into ``file:<data_dir>/assets/ID.ext[?query]`` before
the job is validated (the schema knows only ``builtin:`` and ``file:``), and the rewritten document is what is
stored.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, JSONResponse
from python_multipart.multipart import MultipartParser, parse_options_header

from hairlook.api.deps import Invalid, StrictJSONRoute, get_store, require_disk_space, require_writer, state
from hairlook.api.submission import asset_path, assets_dir
from hairlook.config import Settings
from hairlook.contract import Asset, AssetList, answer
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget
from hairlook.schema.sources import ASSET_PREFIX
from hairlook.store import AssetRecord, NotFound
from hairlook.worker import service_policy

router = APIRouter(prefix="/v1/assets", tags=["assets"], route_class=StrictJSONRoute)

EXTENSIONS: dict[str, str] = {".hair": "hair", ".obj": "obj", ".usd": "usd", ".usda": "usd", ".usdc": "usd",
                              ".usdz": "usd"}
USD_CHECK_TIMEOUT_S = 120.0
_CHUNK = 1 << 16

__all__ = ["EXTENSIONS", "router"]

def asset_view(rec: AssetRecord) -> dict[str, Any]:
    return {**rec.to_json(), "source": f"{ASSET_PREFIX}{rec.id}", "url": f"/v1/assets/{rec.id}"}


# ------------------------------------------------------------------------------------------------ upload
class _Upload:
    """A streaming multipart reader: the part named ``file`` goes to ``tmp`` (hashed, counted, at most
    ``limit`` bytes); other parts are ignored (at most 64 KiB of them in all)."""

    def __init__(self, boundary: bytes, tmp, limit: int):
        self.tmp, self.limit = tmp, limit
        self.sha = hashlib.sha256()
        self.size = 0
        self.other = 0
        self.filename: str | None = None
        self.files = 0
        self._field = self._value = b""
        self._headers: dict[bytes, bytes] = {}
        self._is_file = False
        self.too_big = False
        self.parser = MultipartParser(boundary, {
            "on_part_begin": self._part_begin, "on_header_field": self._hfield, "on_header_value": self._hvalue,
            "on_header_end": self._hend, "on_headers_finished": self._headers_done, "on_part_data": self._data,
        })

    def _part_begin(self) -> None:
        self._headers, self._is_file = {}, False

    def _hfield(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _hvalue(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _hend(self) -> None:
        self._headers[self._field.lower()] = self._value
        self._field = self._value = b""

    def _headers_done(self) -> None:
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        if opts.get(b"name") == b"file":
            self.files += 1
            self._is_file = self.files == 1
            raw = opts.get(b"filename")
            if self._is_file and raw is not None:
                self.filename = raw.decode("utf-8", "replace")

    def _data(self, data: bytes, start: int, end: int) -> None:
        n = end - start
        if not self._is_file:
            self.other += n
            if self.other > 1 << 16:
                raise HTTPException(413, "the form fields besides 'file' are over 64 KiB")
            return
        if self.size + n > self.limit:
            self.too_big = True
            raise HTTPException(413, f"the upload is over {self.limit} bytes (max_upload_bytes); "
                                     f"at most {self.limit} are accepted")
        chunk = data[start:end]
        self.sha.update(chunk)
        self.tmp.write(chunk)
        self.size += n


def _boundary(request: Request) -> bytes:
    ctype = request.headers.get("content-type", "")
    media, opts = parse_options_header(ctype)
    if media != b"multipart/form-data":
        raise HTTPException(415, f"an asset must be uploaded as multipart/form-data with a part named 'file', "
                                 f"not {ctype or 'no content type'!r}")
    boundary = opts.get(b"boundary")
    if not boundary:
        raise HTTPException(400, "the multipart/form-data content type has no boundary")
    return boundary


def _validate(path: Path, fmt: str, settings: Settings, shown: str) -> None:
    """The loaders a render uses, on the uploaded file (AssetError naming ``shown``, the upload's name)."""
    policy = service_policy(settings)
    budget = Budget.from_settings(settings)

    def named(msg: str) -> str:
        return msg.replace(str(path), shown)

    if fmt == "usd":
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
            roots = [str(root) for root in (policy.roots or ())]
            limits = json.dumps({k: getattr(budget, k) for k in ("max_points", "max_points_cap", "max_job_points",
                                                                 "max_asset_bytes", "max_job_bytes")})
            r = subprocess.run([sys.executable, "-m", "hairlook.assets.usd_check", str(path), limits, *roots],
                               capture_output=True, text=True, timeout=USD_CHECK_TIMEOUT_S, env=env, check=False)
        except subprocess.TimeoutExpired:
            raise AssetError(f"{shown}: reading the USD file took over {USD_CHECK_TIMEOUT_S:.0f} s") from None
        if r.returncode == 0:
            return
        if r.returncode == 3:
            raise AssetError(named(r.stdout.strip().splitlines()[-1] if r.stdout.strip() else
                                   f"{shown}: not a readable USD file"))
        raise AssetError(f"{shown}: the USD reader crashed on this file (exit {r.returncode})")
    try:
        if fmt == "hair":
            from hairlook.assets.groom_types import check_groom
            from hairlook.assets.hairfile import read_hair

            check_groom(read_hair(path, policy=policy, budget=budget).to_groom(), shown)
        else:
            from hairlook.assets.meshes import read_obj

            read_obj(path, policy=policy, budget=budget)
    except AssetError as e:
        raise AssetError(named(str(e))) from None


def _keep(tmp: Path, final: Path) -> None:
    if final.is_file():
        tmp.unlink(missing_ok=True)
    else:
        os.replace(tmp, final)


@router.post("", status_code=201, dependencies=[Depends(require_writer), Depends(require_disk_space)],
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["file"],
                 "properties": {"file": {"type": "string", "format": "binary",
                                         "description": "a .hair, .usd/.usda/.usdc/.usdz or .obj file"}}}}}}},
             response_model=Asset, response_model_exclude_unset=True,
             responses={507: {"description": "the data directory's disk has less than min_free_bytes free"},
                        200: {"model": Asset, "description": "the same content was uploaded before: that asset"},
                        400: {"description": "malformed multipart body or no 'file' part"},
                        401: {"description": "no or a bad token"},
                        413: {"description": "the file is over max_upload_bytes"},
                        415: {"description": "not multipart/form-data, or an unsupported file extension"},
                        422: {"description": "the loaders refuse the file (their one-line reason)"}})
async def upload_asset(request: Request) -> JSONResponse:
    st = state(request)
    settings = st.settings
    store = get_store(request)
    boundary = _boundary(request)
    limit = settings.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit + (1 << 17):
        raise HTTPException(413, f"the upload is {int(declared)} bytes; at most {limit} are accepted "
                                 "(max_upload_bytes)")
    folder = assets_dir(settings)
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=".upload-", suffix=".part", dir=folder)
    tmp = Path(tmp_name)
    kept = False
    try:
        with os.fdopen(fd, "wb") as f:
            up = _Upload(boundary, f, limit)
            try:
                async for chunk in request.stream():
                    for i in range(0, len(chunk), _CHUNK):
                        up.parser.write(chunk[i:i + _CHUNK])
                up.parser.finalize()
            except HTTPException:
                raise
            except Exception as e:   # the multipart parser's errors
                raise HTTPException(400, f"malformed multipart body: {e}") from None
        if up.files == 0 or up.filename is None:
            raise HTTPException(400, "no file: send one multipart part named 'file' with a filename")
        if up.files > 1:
            raise HTTPException(400, "one file per upload: the body has several parts named 'file'")
        filename = Path(up.filename.replace("\\", "/")).name
        ext = Path(filename).suffix.lower()
        fmt = EXTENSIONS.get(ext)
        if fmt is None:
            raise HTTPException(415, f"file {filename!r}: extension {ext or '(none)'!r} is not an asset type; "
                                     f"allowed: {', '.join(EXTENSIONS)}")
        if up.size == 0:
            raise Invalid(f"{filename}: the file is empty")
        asset_id = up.sha.hexdigest()
        final = folder / f"{asset_id}{ext}"
        try:
            existing = await anyio.to_thread.run_sync(store.get_asset, asset_id)
        except NotFound:
            existing = None
        if existing is not None and asset_path(settings, existing).is_file():
            return JSONResponse(answer(Asset, asset_view(existing)), status_code=200,
                                headers={"Location": f"/v1/assets/{asset_id}"})
        # validate under the final name's extension (the loaders pick the format by it)
        checked = tmp.with_suffix(ext)   # still the upload's own (random) name: concurrent uploads never meet
        os.replace(tmp, checked)
        tmp = checked
        try:
            await anyio.to_thread.run_sync(_validate, tmp, fmt, settings, filename)
        except AssetError as e:
            raise Invalid(str(e)) from None
        await anyio.to_thread.run_sync(_keep, tmp, final)
        kept = True
        rec, created = await anyio.to_thread.run_sync(
            lambda: store.add_asset(asset_id, filename, fmt, up.size))
        return JSONResponse(answer(Asset, asset_view(rec)), status_code=201 if created else 200,
                            headers={"Location": f"/v1/assets/{asset_id}"})
    finally:
        if not kept:
            tmp.unlink(missing_ok=True)


@router.get("", response_model=AssetList, response_model_exclude_unset=True)
async def list_assets(
    request: Request,
    kind: Annotated[str | None, Query(max_length=32, description="hair | obj | usd")] = None,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> dict[str, Any]:
    store = get_store(request)
    records, next_cursor = await anyio.to_thread.run_sync(
        lambda: store.list_assets(kind=kind, limit=limit, cursor=cursor))
    return {"assets": [asset_view(r) for r in records], "next_cursor": next_cursor}


@router.get("/{asset_id}", response_model=Asset, response_model_exclude_unset=True,
            responses={404: {"description": "no such asset"}})
async def get_asset(request: Request, asset_id: str) -> dict[str, Any]:
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.get_asset, asset_id)
    return asset_view(rec)


@router.get("/{asset_id}/content", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}},
                       404: {"description": "no such asset, or its file is missing"}})
async def get_asset_content(request: Request, asset_id: str) -> FileResponse:
    """The uploaded bytes (what a distributed worker fetches; their SHA-256 is the id)."""
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.get_asset, asset_id)
    path = asset_path(state(request).settings, rec)
    if not path.is_file():
        raise HTTPException(404, f"asset {asset_id}: its file is missing on the service")
    return FileResponse(path, media_type="application/octet-stream", filename=rec.filename)
