"""USD readers (usd-core / pxr): ``BasisCurves`` grooms and ``Mesh`` heads, vectorised with numpy.

Curves (``read_usd_curves``):
* ``type = linear``: the control points are the polyline.
* ``type = cubic`` with ``basis`` bezier | bspline | catmullRom: every span is converted to Bezier form and cut
  into n uniform pieces, n = ceil(sqrt(0.75 * M / tolerance)) with M = max |P0 - 2P1 + P2|, |P1 - 2P2 + P3|
  (the second-difference bound of a cubic: the polyline deviates from the curve by at most ``tolerance``),
  clamped to [1, max_subdiv]. ``wrap``: nonperiodic, periodic (closed) and pinned (phantom end points
  2 P0 - P1 and 2 Pn-1 - Pn-2, so bspline / catmullRom curves reach their end points).
* widths (diameters; radius = width / 2): ``primvars:widths`` overrides the ``widths`` attribute when it has a
  value; interpolation constant (1 value), uniform (1 per curve), varying / faceVarying (1 per span end),
  vertex (1 per control point, evaluated with the curve's basis). Without widths the ``width`` parameter
  of the source applies.
* positions and widths are taken at the default time code and moved by the prim's local-to-world transform
  (widths scaled by the cube root of its determinant). No up-axis or metersPerUnit conversion is made.
* a stage with several BasisCurves prims needs ``prim=``; the error lists the candidates.

Meshes (``read_usd_mesh``): faceVertexCounts / faceVertexIndices triangulated as fans (holes ignored, the
subdivision cage is rendered as is), ``orientation = leftHanded`` flips the winding, normals from
``primvars:normals`` / ``normals`` (vertex / varying or faceVarying / uniform interpolation), otherwise
area-weighted vertex normals.

Files (``_open_stage``): the root layer and every layer it pulls in (sublayers, references, payloads, in every
variant, recursively) go through the access policy (regular files inside the allowed roots) before usd-core opens
them; their sizes together must fit the budget's max_asset_bytes, binary (crate) layers, also inside .usdz
packages, are pre-checked by ``usd_crate.check_crate`` (declared array sizes against the file and the budget) and
a package's entries must be stored uncompressed, as .usdz requires. After the stage is open, and again after the
values are read, every layer the stage used must be one of those checked (value clips or asset-path expressions
that name other files are refused). At most 256 layers.
"""

from __future__ import annotations

import os
import struct
import zipfile
from pathlib import Path

import numpy as np

from hairlook.assets.access import AccessPolicy, policy_or_default, resolve_asset_path
from hairlook.assets.groom_types import Groom, check_groom
from hairlook.assets.numeric import quiet_numpy, to_float32
from hairlook.assets.usd_crate import CRATE_MAGIC, check_crate
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget, InputRefused, budget_or_default, open_regular

CUBIC_BASES = ("bezier", "bspline", "catmullRom")

# Bezier control points of one span from its four basis control points: B = M @ Q.
_TO_BEZIER = {
    "bspline": np.array([[1, 4, 1, 0], [0, 4, 2, 0], [0, 2, 4, 0], [0, 1, 4, 1]], np.float64) / 6.0,
    "catmullRom": np.array([[0, 6, 0, 0], [-1, 6, 1, 0], [0, 1, 6, -1], [0, 0, 6, 0]], np.float64) / 6.0,
    "bezier": np.eye(4),
}


def _pxr():
    try:
        from pxr import Gf, Usd, UsdGeom  # noqa: F401
    except ImportError as e:  # pragma: no cover - usd-core is a dependency
        raise AssetError(f"USD support needs the 'usd-core' package: {e}") from None
    from pxr import Usd, UsdGeom
    return Usd, UsdGeom


MAX_LAYERS = 256


def _split_identifier(identifier: str) -> tuple[str, str]:
    """(file path, package-inner path or '') of a layer identifier (format arguments dropped)."""
    from pxr import Ar, Sdf

    path, _args = Sdf.Layer.SplitIdentifier(identifier)
    if path.endswith("]") and "[" in path:
        outer, inner = Ar.SplitPackageRelativePathOuter(path)
        return outer, inner
    return path, ""


def _precheck_file(real: Path, name: str, budget: Budget, max_elements: int) -> None:
    """Crate layers (and every crate entry of a .usdz package) through check_crate; packages must store their
    entries uncompressed."""
    try:
        f, size = open_regular(real, budget.max_asset_bytes, nofollow=True)
    except InputRefused as e:
        raise AssetError(f"{name}: cannot read USD file {real}: {e}") from None
    with f:
        magic = f.read(8)
        if magic == CRATE_MAGIC:
            check_crate(f, f"{name} (layer {real})", budget.max_asset_bytes, max_elements, 0, size)
            return
        if magic[:4] != b"PK\x03\x04":
            return                                          # a text layer: its size is its bound
        f.seek(0)
        try:
            zf = zipfile.ZipFile(f)
            infos = zf.infolist()
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise AssetError(f"{name}: {real} is not a valid .usdz package: {e}") from None
        if len(infos) > 4 * MAX_LAYERS:
            raise AssetError(f"{name}: package {real} has {len(infos)} entries (at most {4 * MAX_LAYERS})")
        for info in infos:
            if info.compress_type != zipfile.ZIP_STORED:
                raise AssetError(f"{name}: package {real} entry {info.filename!r} is compressed; .usdz packages "
                                 "store their files uncompressed")
            f.seek(info.header_offset)
            local = f.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise AssetError(f"{name}: package {real} entry {info.filename!r} has no valid local header")
            n_name, n_extra = struct.unpack_from("<HH", local, 26)
            start = info.header_offset + 30 + n_name + n_extra
            if start + info.file_size > size:
                raise AssetError(f"{name}: package {real} entry {info.filename!r} lies outside the file")
            f.seek(start)
            if f.read(8) == CRATE_MAGIC:
                check_crate(f, f"{name} (layer {real}[{info.filename}])", budget.max_asset_bytes, max_elements,
                            start, info.file_size)


def _clip_asset_paths(layer, policy: AccessPolicy, name: str) -> list[str]:
    """Asset paths of the value clips authored in a layer (every prim spec, inside variants too): usd-core opens
    them with the stage, so they are checked like references. Clip templates (file patterns) cannot be checked
    before opening and are refused under a restricted policy."""
    out: list[str] = []
    stack = list(layer.rootPrims)
    while stack:
        spec = stack.pop()
        stack.extend(spec.nameChildren)
        for vset in spec.variantSets.values():
            stack.extend(v.primSpec for v in vset.variants.values())
        sets = []
        if spec.HasInfo("clips"):
            sets = [d for d in dict(spec.GetInfo("clips")).values() if isinstance(d, dict)]
        for clip_set in sets:
            for key in ("assetPaths", "manifestAssetPath"):
                val = clip_set.get(key)
                items = [val] if val is None or isinstance(val, str) or hasattr(val, "path") else list(val)
                for a in items:
                    p = getattr(a, "path", a)
                    if isinstance(p, str) and p:
                        out.append(p)
            if clip_set.get("templateAssetPath") and policy.restricted:
                raise AssetError(f"{name}: value clips from a file template ({clip_set['templateAssetPath']!r} at "
                                 f"{spec.path}) cannot be checked against the asset roots; allowed: "
                                 f"{policy.describe()}")
    return out


def _open_layers(root: Path, name: str, policy: AccessPolicy, budget: Budget, max_elements: int):
    """Check and open the root layer and every layer it depends on; returns (layers, approved file paths)."""
    from pxr import Sdf

    approved: set[str] = set()
    total = 0
    layers = []
    seen: set[str] = set()
    queue: list[tuple[str, str]] = [(str(root), "")]
    while queue:
        identifier, how = queue.pop(0)
        outer, inner = _split_identifier(identifier)
        field = f"USD {how}" if how else None
        real = resolve_asset_path(outer, None, policy, field=field, max_bytes=budget.max_asset_bytes,
                                  what="USD file")
        key = str(real)
        if key not in approved:
            total += os.stat(real).st_size
            budget.check_bytes(total, name, "USD layers together")
            _precheck_file(real, name, budget, max_elements)
            approved.add(key)
        layer_id = f"{key}[{inner}]" if inner else key
        if layer_id in seen:
            continue
        seen.add(layer_id)
        if len(seen) > MAX_LAYERS:
            raise AssetError(f"{name}: the stage pulls in more than {MAX_LAYERS} layers")
        try:
            layer = Sdf.Layer.Find(layer_id)
            if layer:
                layer.Reload()   # the file may have changed since this process last opened it
            else:
                layer = Sdf.Layer.FindOrOpen(layer_id)
        except Exception as e:  # pxr raises Tf.ErrorException
            msg = " ".join(str(e).split())
            raise AssetError(f"{name}: cannot open USD stage: {layer_id}: {msg[:400]}") from None
        if not layer:
            raise AssetError(f"{name}: cannot open USD stage: {layer_id} is not a USD layer")
        layers.append(layer)
        for dep in layer.GetCompositionAssetDependencies():
            if dep:
                queue.append((layer.ComputeAbsolutePath(dep), f"layer @{dep}@ used by {layer_id}"))
        for dep in _clip_asset_paths(layer, policy, name):
            queue.append((layer.ComputeAbsolutePath(dep), f"value clip @{dep}@ used by {layer_id}"))
    return layers, approved


def layer_files(path: str | Path, policy: AccessPolicy | None = None, budget: Budget | None = None) -> list[Path]:
    """Every file a USD stage of ``path`` reads (the root layer first, then sublayers, references and payloads,
    as ``_open_stage`` checks them); what a render of it depends on (hairlook.worker.reuse hashes them)."""
    policy = policy_or_default(policy)
    budget = budget_or_default(budget)
    root = resolve_asset_path(path, None, policy, max_bytes=budget.max_asset_bytes, what="USD file")
    _, approved = _open_layers(root, str(path), policy, budget, 4 * budget.max_points)
    return [root, *sorted(Path(p) for p in approved if p != str(root))]


def _check_used_layers(stage, approved: set[str], name: str, policy: AccessPolicy) -> None:
    """Every layer the stage has used must be one the pre-check approved."""
    for layer in stage.GetUsedLayers():
        if layer.anonymous:
            continue
        outer, _ = _split_identifier(layer.realPath or layer.identifier)
        if outer and os.path.realpath(outer) not in approved:
            raise AssetError(f"{name}: the stage used the layer {layer.identifier!r}, which is not among the layers "
                             f"checked before opening (value clips or asset-path expressions naming other files are "
                             f"not supported); allowed: {policy.describe()}")


def _open_stage(path: Path, policy: AccessPolicy | None = None, budget: Budget | None = None,
                max_elements: int | None = None):
    """(stage, approved layer files) of a USD file, every layer checked first (see the module docstring)."""
    Usd, _ = _pxr()
    policy = policy_or_default(policy)
    budget = budget_or_default(budget)
    max_elements = 4 * budget.max_points if max_elements is None else max_elements
    name = str(path)
    root = resolve_asset_path(path, None, policy, max_bytes=budget.max_asset_bytes, what="USD file")
    layers, approved = _open_layers(root, name, policy, budget, max_elements)
    try:
        stage = Usd.Stage.Open(layers[0], load=Usd.Stage.LoadAll)
    except Exception as e:  # pxr raises Tf.ErrorException
        msg = " ".join(str(e).split())
        raise AssetError(f"{path}: cannot open USD stage: {msg[:400]}") from None
    if stage is None:
        raise AssetError(f"{path}: cannot open USD stage")
    _check_used_layers(stage, approved, name, policy)
    return stage, approved, layers      # the caller keeps the checked layers alive while it reads


def _select_prim(stage, path: Path, prim_path: str | None, schema, kind: str):
    if prim_path:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim or not prim.IsValid():
            raise AssetError(f"{path}: no prim at {prim_path}")
        if not prim.IsA(schema):
            raise AssetError(f"{path}: prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not {kind}")
        return prim
    from pxr import Usd

    found = [p for p in stage.Traverse(Usd.TraverseInstanceProxies()) if p.IsA(schema)]
    if not found:
        raise AssetError(f"{path}: the stage holds no {kind} prim")
    if len(found) > 1:
        names = ", ".join(str(p.GetPath()) for p in found[:8]) + (" ..." if len(found) > 8 else "")
        raise AssetError(f"{path}: the stage holds {len(found)} {kind} prims ({names}); select one with "
                         f"?prim=PATH")
    return found[0]


def _open_prim(path: Path, prim: str | None, schema: str, max_points: int | None, budget: Budget,
               policy: AccessPolicy | None):
    """What every reader starts with: the point limit, the stage opened through the access policy and the
    budget, the one prim of ``schema`` (a UsdGeom class name) chosen. Returns (stage, approved layers, prim,
    its name for messages, the point limit)."""
    policy = policy_or_default(policy)
    max_points = budget.point_limit(max_points, str(path))
    stage, approved, _layers = _open_stage(path, policy, budget, 4 * max_points)
    p = _select_prim(stage, path, prim, getattr(_pxr()[1], schema), schema)
    return stage, approved, p, f"{path}:{p.GetPath()}", max_points


def _as_array(value, dtype, attr: str, cols: int | None = None, where: str = "") -> np.ndarray:
    """An attribute's value as a numeric numpy array (rows of ``cols``); AssetError when it is not one."""
    if value is None:
        return np.zeros((0, cols) if cols else 0, dtype)
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as e:
        raise AssetError(f"{where}: attribute {attr} is not a numeric array ({' '.join(str(e).split())[:120]})") \
            from None
    if a.dtype.kind not in "iufb":
        raise AssetError(f"{where}: attribute {attr} holds {a.dtype} values, not numbers")
    if cols:
        if a.size % cols:
            raise AssetError(f"{where}: attribute {attr} has {a.size} values, not a multiple of {cols}")
        a = a.reshape(-1, cols)
    elif a.ndim != 1:
        raise AssetError(f"{where}: attribute {attr} is not a list of scalars (shape {a.shape})")
    return a


def _world_transform(prim):
    from pxr import Usd, UsdGeom

    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), np.float64)
    # Gf matrices are row-vector: p' = p @ M[:3,:3] + M[3,:3]
    lin, tr = m[:3, :3], m[3, :3]
    return lin, tr


def _apply_transform(p: np.ndarray, lin: np.ndarray, tr: np.ndarray) -> np.ndarray:
    if np.array_equal(lin, np.eye(3)) and not tr.any():
        return p
    return p.astype(np.float64) @ lin + tr


# ------------------------------------------------------------------------------------------------ curves
def _widths(curves, prim):
    """(values float64[k], interpolation) of primvars:widths when authored, else of widths, else (None, '')."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("widths")
    if pv and pv.HasAuthoredValue():
        vals = pv.ComputeFlattened()
        if vals is not None:
            return np.asarray(vals, np.float64).reshape(-1), pv.GetInterpolation()
    attr = curves.GetWidthsAttr()
    if attr.HasAuthoredValue():
        vals = attr.Get()
        if vals is not None:
            return np.asarray(vals, np.float64).reshape(-1), curves.GetWidthsInterpolation()
    return None, ""


def _extend_curves(data: np.ndarray, counts: np.ndarray, wrap: str, ctype: str, basis: str):
    """Rewrite periodic / pinned curves as nonperiodic ones with the same spans. data: float64[N, C]."""
    if wrap == "nonperiodic" or (wrap == "pinned" and (ctype == "linear" or basis == "bezier")):
        return data, counts
    off = np.zeros(counts.shape[0] + 1, np.int64)
    np.cumsum(counts, out=off[1:])
    first = off[:-1]
    if wrap == "periodic":
        extra = 1 if (ctype == "linear" or basis == "bezier") else 3
        # new curve = its points followed by its first 'extra' points (mod count)
        new_counts = counts + extra
        new_off = np.zeros_like(off)
        np.cumsum(new_counts, out=new_off[1:])
        local = np.arange(new_off[-1], dtype=np.int64) - np.repeat(new_off[:-1], new_counts)
        src = np.repeat(first, new_counts) + local % np.repeat(counts, new_counts)
        return data[src], new_counts
    # pinned bspline / catmullRom: phantom points 2 P0 - P1 before and 2 P[n-1] - P[n-2] after
    new_counts = counts + 2
    new_off = np.zeros_like(off)
    np.cumsum(new_counts, out=new_off[1:])
    out = np.empty((new_off[-1], data.shape[1]), np.float64)
    local = np.arange(new_off[-1], dtype=np.int64) - np.repeat(new_off[:-1], new_counts)
    inner = (local >= 1) & (local <= np.repeat(counts, new_counts))
    out[inner] = data[(np.repeat(first, new_counts) + local - 1)[inner]]
    last = off[1:] - 1
    out[new_off[:-1]] = 2.0 * data[first] - data[first + 1]
    out[new_off[1:] - 1] = 2.0 * data[last] - data[last - 1]
    return out, new_counts


def _extended_counts(counts: np.ndarray, wrap: str, ctype: str, basis: str) -> np.ndarray:
    """Vertex counts after _extend_curves (which keeps every curve's span count)."""
    if wrap == "periodic":
        return counts + (1 if (ctype == "linear" or basis == "bezier") else 3)
    if wrap == "pinned" and ctype == "cubic" and basis != "bezier":
        return counts + 2
    return counts


def _span_counts(counts: np.ndarray, ctype: str, basis: str) -> np.ndarray:
    if ctype == "linear":
        return counts - 1
    if basis == "bezier":
        return (counts - 4) // 3 + 1
    return counts - 3


@quiet_numpy
def read_usd_curves(path: str | Path, prim: str | None = None, tolerance: float | None = None,
                    max_subdiv: int = 64, width: float = 0.01, max_points: int | None = None, *,
                    budget: Budget | None = None, policy: AccessPolicy | None = None) -> Groom:
    """Read one BasisCurves prim as a Groom (polylines; cubic curves tessellated to ``tolerance``).

    ``max_points`` None: the budget's limit. Every layer goes through the access policy and the budget first
    (``_open_stage``)."""
    path = Path(path)
    budget = budget_or_default(budget)
    stage, approved, p, name, max_points = _open_prim(path, prim, "BasisCurves", max_points, budget, policy)
    curves = _pxr()[1].BasisCurves(p)

    counts = _as_array(curves.GetCurveVertexCountsAttr().Get(), np.int64, "curveVertexCounts", where=name)
    pts_val = curves.GetPointsAttr().Get()
    n_pts_decl = 0 if pts_val is None else len(pts_val)
    if counts.shape[0] == 0:
        raise AssetError(f"{name}: the curves prim has zero curves (curveVertexCounts is empty)")
    if counts.shape[0] > max_points or n_pts_decl > max_points:
        raise AssetError(f"{name}: absurd count: {counts.shape[0]} curves, {n_pts_decl} points (limit "
                         f"{max_points}); raise the limit with ?max_points=N")
    budget.check_points(n_pts_decl, name, max_points)
    pts = to_float32(_as_array(pts_val, None, "points", 3, where=name), name, "point")
    del pts_val
    if np.any(counts < 1):
        bad = int(np.flatnonzero(counts < 1)[0])
        raise AssetError(f"{name}: curve {bad} has {int(counts[bad])} vertices")
    if int(counts.sum()) != pts.shape[0]:
        raise AssetError(f"{name}: curveVertexCounts sum to {int(counts.sum())} but the prim has {pts.shape[0]} "
                         "points")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise AssetError(f"{name}: point {bad} is not finite (NaN/Inf): {pts[bad].tolist()}")

    ctype = curves.GetTypeAttr().Get() or "cubic"
    basis = curves.GetBasisAttr().Get() or "bezier"
    wrap = curves.GetWrapAttr().Get() or "nonperiodic"
    if ctype not in ("linear", "cubic"):
        raise AssetError(f"{name}: unsupported curve type {ctype!r} (linear or cubic)")
    if ctype == "cubic" and basis not in CUBIC_BASES:
        raise AssetError(f"{name}: unsupported cubic basis {basis!r} (allowed: {', '.join(CUBIC_BASES)})")
    if wrap not in ("nonperiodic", "periodic", "pinned"):
        raise AssetError(f"{name}: unsupported wrap {wrap!r}")

    # minimum vertex counts and bezier's 3k+1 rule
    if ctype == "linear":
        need = 2
    elif basis == "bezier":
        need = 3 if wrap == "periodic" else 4
    else:
        need = {"nonperiodic": 4, "periodic": 3, "pinned": 2}[wrap]
    if np.any(counts < need):
        bad = int(np.flatnonzero(counts < need)[0])
        raise AssetError(f"{name}: curve {bad} has {int(counts[bad])} vertex(es); a {wrap} {ctype}"
                         f"{'' if ctype == 'linear' else ' ' + basis} curve needs at least {need}")
    if ctype == "cubic" and basis == "bezier":
        bad_mask = (counts % 3 != 0) if wrap == "periodic" else ((counts - 4) % 3 != 0)
        if np.any(bad_mask):
            bad = int(np.flatnonzero(bad_mask)[0])
            rule = "3k" if wrap == "periodic" else "3k + 1"
            raise AssetError(f"{name}: bezier curve {bad} has {int(counts[bad])} vertices; it needs {rule}")

    wv, interp = _widths(curves, p)
    n_curves = counts.shape[0]
    spans = _span_counts(_extended_counts(counts, wrap, ctype, basis), ctype, basis)     # per curve
    n_varying_per_curve = spans + (0 if wrap == "periodic" else 1)
    expect = {"constant": 1, "uniform": n_curves, "varying": int(n_varying_per_curve.sum()),
              "faceVarying": int(n_varying_per_curve.sum()), "vertex": int(counts.sum())}
    if wv is None:
        wv, interp = np.array([float(width)]), "constant"
    if interp not in expect:
        raise AssetError(f"{name}: unsupported widths interpolation {interp!r}")
    if wv.shape[0] != expect[interp]:
        raise AssetError(f"{name}: {wv.shape[0]} widths for {interp} interpolation; {n_curves} curves with "
                         f"{int(counts.sum())} vertices need {expect[interp]}")
    if not (np.isfinite(wv).all() and (wv >= 0).all()):
        raise AssetError(f"{name}: widths contain negative or non-finite values")

    lin, tr = _world_transform(p)
    wscale = abs(float(np.linalg.det(lin))) ** (1.0 / 3.0)
    P = _apply_transform(pts.astype(np.float64), lin, tr)
    per_vertex_w = interp == "vertex"
    data = np.concatenate([P, wv[:, None]], axis=1) if per_vertex_w else P
    data, ecounts = _extend_curves(data, counts, wrap, ctype, basis)

    if ctype == "linear":
        pos = data[:, :3]
        if per_vertex_w:
            w = data[:, 3]
        elif interp == "constant":
            w = np.full(pos.shape[0], wv[0])
        elif interp == "uniform":
            w = np.repeat(wv, ecounts)
        else:  # varying: one per vertex, periodic curves reuse the first value for the closing point
            eoff = np.zeros(n_curves + 1, np.int64)
            np.cumsum(ecounts, out=eoff[1:])
            local = np.arange(eoff[-1], dtype=np.int64) - np.repeat(eoff[:-1], ecounts)
            voff = np.zeros(n_curves + 1, np.int64)
            np.cumsum(spans + (0 if wrap == "periodic" else 1), out=voff[1:])
            nv = spans + (0 if wrap == "periodic" else 1)
            w = wv[np.repeat(voff[:-1], ecounts) + local % np.repeat(nv, ecounts)]
        out_counts = ecounts
    else:
        pos, w, out_counts = _tessellate(data, ecounts, spans, basis, tolerance, int(max_subdiv), interp, wv,
                                         wrap, max_points, name)
    if pos.shape[0] > max_points:
        raise AssetError(f"{name}: {pos.shape[0]} points after tessellation (limit {max_points}); raise "
                         "?tolerance or ?max_points")
    budget.check_points(pos.shape[0], name, max_points)
    off = np.zeros(out_counts.shape[0] + 1, np.int64)
    np.cumsum(out_counts, out=off[1:])
    g = Groom(to_float32(pos, name, "point (after the prim's transform)"),
              to_float32(0.5 * wscale * w, name, "radius (half width, after the prim's transform)"), off)
    g = check_groom(g, name, max_points)
    _check_used_layers(stage, approved, name, policy)
    budget.charge_points(g.num_points)
    return g


def _tessellate(data, counts, spans, basis, tolerance, max_subdiv, interp, wv, wrap, max_points, name):
    """Cubic curves -> polylines. data float64[N, 3 or 4] of nonperiodic curves (4th column: vertex widths)."""
    n_curves = counts.shape[0]
    step = 3 if basis == "bezier" else 1
    off = np.zeros(n_curves + 1, np.int64)
    np.cumsum(counts, out=off[1:])
    span_curve = np.repeat(np.arange(n_curves, dtype=np.int64), spans)
    span_off = np.zeros(n_curves + 1, np.int64)
    np.cumsum(spans, out=span_off[1:])
    local = np.arange(span_off[-1], dtype=np.int64) - span_off[:-1][span_curve]
    first = off[:-1][span_curve] + step * local                              # first control point of each span
    Q = data[first[:, None] + np.arange(4)[None, :]]                         # [M, 4, C]
    B = np.einsum("ij,mjc->mic", _TO_BEZIER[basis], Q)                       # Bezier control points

    bp = B[:, :, :3]
    if tolerance is None:
        lo, hi = data[:, :3].min(axis=0), data[:, :3].max(axis=0)
        tolerance = max(1e-3 * float(np.linalg.norm(hi - lo)), 1e-12)
    m = np.maximum(np.linalg.norm(bp[:, 0] - 2 * bp[:, 1] + bp[:, 2], axis=1),
                   np.linalg.norm(bp[:, 1] - 2 * bp[:, 2] + bp[:, 3], axis=1))
    n = np.clip(np.ceil(np.sqrt(0.75 * m / tolerance)), 1, max_subdiv).astype(np.int64)
    per_curve = np.bincount(span_curve, weights=n, minlength=n_curves).astype(np.int64) + 1
    total = int(per_curve.sum())
    if total > max_points:
        raise AssetError(f"{name}: tessellation to tolerance {tolerance:g} needs {total} points (limit "
                         f"{max_points}); raise ?tolerance or ?max_points")

    # samples: span k contributes t = i / n_k, i = 0..n_k-1; each curve then ends with t = 1 of its last span.
    samp_span = np.repeat(np.arange(n.shape[0], dtype=np.int64), n)
    samp_off = np.zeros(n.shape[0] + 1, np.int64)
    np.cumsum(n, out=samp_off[1:])
    n_s = int(samp_off[-1])
    out_off = np.zeros(n_curves + 1, np.int64)
    np.cumsum(per_curve, out=out_off[1:])
    out_span = np.empty(total, np.int64)
    t = np.empty(total, np.float64)
    dest = np.arange(n_s, dtype=np.int64) + span_curve[samp_span]   # one end point per earlier curve
    out_span[dest] = samp_span
    t[dest] = (np.arange(n_s, dtype=np.int64) - samp_off[:-1][samp_span]) / n[samp_span]
    out_span[out_off[1:] - 1] = span_off[1:] - 1
    t[out_off[1:] - 1] = 1.0
    samp_span = out_span
    s = 1.0 - t
    basis_w = np.stack([s * s * s, 3 * s * s * t, 3 * s * t * t, t * t * t], axis=1)   # [P, 4]
    pos = np.einsum("pk,pkc->pc", basis_w, bp[samp_span])
    if interp == "vertex":
        w = np.einsum("pk,pk->p", basis_w, B[samp_span, :, 3])
    elif interp == "constant":
        w = np.full(pos.shape[0], wv[0])
    elif interp == "uniform":
        w = wv[span_curve[samp_span]]
    else:  # varying: linear between the values at the span's ends
        nv = spans + (0 if wrap == "periodic" else 1)
        voff = np.zeros(n_curves + 1, np.int64)
        np.cumsum(nv, out=voff[1:])
        c = span_curve[samp_span]
        j = local[samp_span]
        w0 = wv[voff[:-1][c] + j % nv[c]]
        w1 = wv[voff[:-1][c] + (j + 1) % nv[c]]
        w = (1 - t) * w0 + t * w1
    return pos, w, per_curve


# ------------------------------------------------------------------------------------------------ meshes
@quiet_numpy
def read_usd_mesh(path: str | Path, prim: str | None = None, max_points: int | None = None, *,
                  budget: Budget | None = None, policy: AccessPolicy | None = None):
    """Read one UsdGeom.Mesh prim (world space) as a hairlook Mesh (triangles, unit normals).

    ``max_points`` None: the budget's limit. Every layer goes through the access policy and the budget first."""
    from hairlook.assets.meshes import Mesh, vertex_normals

    path = Path(path)
    budget = budget_or_default(budget)
    stage, approved, p, name, max_points = _open_prim(path, prim, "Mesh", max_points, budget, policy)
    UsdGeom = _pxr()[1]
    mesh = UsdGeom.Mesh(p)
    fvc = _as_array(mesh.GetFaceVertexCountsAttr().Get(), np.int64, "faceVertexCounts", where=name)
    fvi = _as_array(mesh.GetFaceVertexIndicesAttr().Get(), np.int64, "faceVertexIndices", where=name)
    pts_val = mesh.GetPointsAttr().Get()
    n_pts = 0 if pts_val is None else len(pts_val)
    if n_pts > max_points or fvi.shape[0] > 4 * max_points:
        raise AssetError(f"{name}: absurd count: {n_pts} points, {fvi.shape[0]} face vertices (limit {max_points})")
    budget.check_points(n_pts, name, max_points)
    pts = _as_array(pts_val, np.float64, "points", 3, where=name)
    del pts_val
    if fvc.shape[0] == 0 or pts.shape[0] == 0:
        raise AssetError(f"{name}: mesh has no faces")
    if np.any(fvc < 3):
        bad = int(np.flatnonzero(fvc < 3)[0])
        raise AssetError(f"{name}: face {bad} has {int(fvc[bad])} vertices (at least 3 needed)")
    if int(fvc.sum()) != fvi.shape[0]:
        raise AssetError(f"{name}: faceVertexCounts sum to {int(fvc.sum())} but faceVertexIndices has "
                         f"{fvi.shape[0]} entries")
    if fvi.min() < 0 or fvi.max() >= pts.shape[0]:
        raise AssetError(f"{name}: faceVertexIndices out of range [0, {pts.shape[0]})")
    if not np.isfinite(pts).all():
        raise AssetError(f"{name}: mesh has non-finite points")

    # fan triangulation of every face: corners (0, k, k+1), k = 1..count-2
    face_off = np.zeros(fvc.shape[0] + 1, np.int64)
    np.cumsum(fvc, out=face_off[1:])
    ntri = fvc - 2
    tri_face = np.repeat(np.arange(fvc.shape[0], dtype=np.int64), ntri)
    tri_off = np.zeros(fvc.shape[0] + 1, np.int64)
    np.cumsum(ntri, out=tri_off[1:])
    k = np.arange(tri_off[-1], dtype=np.int64) - tri_off[:-1][tri_face] + 1
    base = face_off[:-1][tri_face]
    corners = np.stack([base, base + k, base + k + 1], axis=1)              # face-vertex (corner) indices
    if (mesh.GetOrientationAttr().Get() or "rightHanded") == "leftHanded":
        corners = corners[:, [0, 2, 1]]

    lin, tr = _world_transform(p)
    P = _apply_transform(pts, lin, tr)
    P32 = to_float32(P, name, "point (after the prim's transform)")
    if np.linalg.det(lin) < 0:
        corners = corners[:, [0, 2, 1]]
    normal_xf = np.linalg.inv(lin).T if abs(np.linalg.det(lin)) > 1e-30 else np.eye(3)

    nv, ninterp = None, ""
    pv = UsdGeom.PrimvarsAPI(p).GetPrimvar("normals")
    if pv and pv.HasAuthoredValue():
        nv, ninterp = pv.ComputeFlattened(), pv.GetInterpolation()
    elif mesh.GetNormalsAttr().HasAuthoredValue():
        nv, ninterp = mesh.GetNormalsAttr().Get(), mesh.GetNormalsInterpolation()
    if nv is not None:
        nv = _as_array(nv, np.float64, "normals", 3, where=name) @ normal_xf   # row vectors: n' = n inv(L)^T
        need = {"vertex": pts.shape[0], "varying": pts.shape[0], "faceVarying": fvi.shape[0],
                "uniform": fvc.shape[0]}.get(ninterp)
        if need is None or nv.shape[0] != need or not np.isfinite(nv).all():
            nv = None  # unusable normals: computed below
    if nv is None or ninterp in ("vertex", "varying"):
        idx = fvi[corners].astype(np.uint32)
        if nv is None:
            nrm = vertex_normals(P, idx)
        else:
            ln = np.linalg.norm(nv, axis=1, keepdims=True)
            good = ln[:, 0] > 1e-30
            nrm = np.where(good[:, None], nv / np.maximum(ln, 1e-30), 0.0)
            if not good.all():
                nrm[~good] = vertex_normals(P, idx)[~good]
        return _finish_mesh(Mesh(P32, to_float32(nrm, name, "normal"), idx), stage, approved, name, policy,
                            budget)
    # faceVarying / uniform normals: one GPU vertex per distinct (point, normal) pair
    per_corner = nv if ninterp == "faceVarying" else nv[np.repeat(np.arange(fvc.shape[0]), fvc)]
    ln = np.linalg.norm(per_corner, axis=1, keepdims=True)
    per_corner = np.where(ln > 1e-30, per_corner / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    key = np.concatenate([fvi[:, None].astype(np.float64), np.round(per_corner, 6)], axis=1)
    uniq, first_idx, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    idx = inv[corners].astype(np.uint32)
    return _finish_mesh(Mesh(P32[fvi[first_idx]], to_float32(per_corner[first_idx], name, "normal"), idx), stage,
                        approved, name, policy, budget)


def _finish_mesh(m, stage, approved: set[str], name: str, policy: AccessPolicy, budget: Budget):
    _check_used_layers(stage, approved, name, policy)
    budget.charge_points(m.num_vertices)
    return m


def write_usd_curves(path: str | Path, points: np.ndarray, counts: np.ndarray, *, curve_type: str = "linear",
                     basis: str = "bezier", wrap: str = "nonperiodic", widths: np.ndarray | None = None,
                     widths_interpolation: str = "vertex", prim_path: str = "/Root/Hair",
                     primvar_widths: bool = False) -> None:
    """Write one BasisCurves prim (fixtures, benchmarks)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, Sdf.Path(prim_path).GetParentPath())
    c = UsdGeom.BasisCurves.Define(stage, prim_path)
    c.CreateTypeAttr(curve_type)
    c.CreateBasisAttr(basis)
    c.CreateWrapAttr(wrap)
    c.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(counts, np.int32)))
    c.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32).reshape(-1, 3)))
    if widths is not None:
        w = Vt.FloatArray.FromNumpy(np.ascontiguousarray(widths, np.float32).reshape(-1))
        if primvar_widths:
            pv = UsdGeom.PrimvarsAPI(c.GetPrim()).CreatePrimvar("widths", Sdf.ValueTypeNames.FloatArray,
                                                                 widths_interpolation)
            pv.Set(w)
        else:
            c.CreateWidthsAttr(w)
            c.SetWidthsInterpolation(widths_interpolation)
    stage.GetRootLayer().Export(str(path))


def write_usd_mesh(path: str | Path, points: np.ndarray, face_counts: np.ndarray, face_indices: np.ndarray,
                   prim_path: str = "/Root/Head", normals: np.ndarray | None = None,
                   normals_interpolation: str = "vertex") -> None:
    from pxr import Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, Sdf.Path(prim_path).GetParentPath())
    m = UsdGeom.Mesh.Define(stage, prim_path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32).reshape(-1, 3)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(face_counts, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(face_indices, np.int32)))
    if normals is not None:
        m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, np.float32).reshape(-1, 3)))
        m.SetNormalsInterpolation(normals_interpolation)
    stage.GetRootLayer().Export(str(path))


__all__ = ["read_usd_curves", "read_usd_mesh", "write_usd_curves", "write_usd_mesh"]
