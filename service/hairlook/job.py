"""The hairlook job schema: the one contract shared by the CLI, the service and the C++ renderer.

A job file is JSON. Relative file paths inside it (``file:...`` sources, environment maps) are
resolved relative to the directory of the job file. Every field has a default and a range, and
unknown keys are rejected everywhere.
"""

from __future__ import annotations

import json
import math
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from .sources import parse_groom_source, parse_mesh_source

SCHEMA_VERSION = 1

AOV_NAMES = ("albedo", "specular_albedo", "N", "roughness", "Z", "hair.primitive_id", "hair.model_id")
AovName = Literal["albedo", "specular_albedo", "N", "roughness", "Z", "hair.primitive_id", "hair.model_id"]

# Scalars / vectors. Coordinates are finite and bounded so that float32 stays meaningful.
Coord = Annotated[float, Field(ge=-1.0e6, le=1.0e6, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, le=1.0e6, allow_inf_nan=False)]
Unit01 = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
ColorComp = Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)]
Vec3 = tuple[Coord, Coord, Coord]
RGBNonNeg = tuple[NonNeg, NonNeg, NonNeg]
RGB01 = tuple[Unit01, Unit01, Unit01]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(sum(c * c for c in v))


# ---------------------------------------------------------------------------------------------------- grooms
class GroomTransform(_Model):
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Translation applied after scaling (model space).")
    scale: float = Field(1.0, gt=0.0, le=1.0e6, description="Uniform scale of positions and radii, > 0.")


class HairMaterial(_Model):
    model: Literal["far_field", "chiang"] = Field(
        "far_field", description="Hair BSDF: 'far_field' (RTXCR-style far-field) or 'chiang' (Chiang 2016).")
    melanin: float = Field(0.5, ge=0.0, lt=1.0, description="Melanin concentration in [0, 1).")
    melanin_redness: float = Field(0.0, ge=0.0, le=1.0, description="Fraction of pheomelanin in [0, 1].")
    absorption: RGBNonNeg | None = Field(
        None, description="Absorption coefficient sigma_a (RGB, >= 0, per unit fibre radius); overrides melanin.")
    color: tuple[ColorComp, ColorComp, ColorComp] | None = Field(
        None, description="Desired fibre colour (RGB in (0, 1]); sigma_a from Chiang 2016's colour fit. "
                          "Mutually exclusive with 'absorption'.")
    longitudinal_roughness: float = Field(0.3, ge=0.01, le=1.0, description="beta_m in [0.01, 1].")
    azimuthal_roughness: float = Field(0.3, ge=0.01, le=1.0, description="beta_n in [0.01, 1].")
    cuticle_tilt_deg: float = Field(2.0, ge=-10.0, le=10.0, description="Cuticle scale tilt alpha in degrees.")
    ior: float = Field(1.55, ge=1.0, le=3.0, description="Index of refraction of the fibre.")
    r_mult: float = Field(1.0, ge=0.0, le=10.0, description="R lobe multiplier; values other than 1 are non-physical.")
    tt_mult: float = Field(1.0, ge=0.0, le=10.0, description="TT lobe multiplier; values other than 1 are non-physical.")
    trt_mult: float = Field(1.0, ge=0.0, le=10.0,
                            description="TRT lobe multiplier; values other than 1 are non-physical.")

    @field_validator("color")
    @classmethod
    def _color_xor_absorption(cls, v: Any, info: ValidationInfo) -> Any:
        if v is not None and info.data.get("absorption") is not None:
            raise ValueError("'color' and 'absorption' are mutually exclusive: give either "
                             "scene.grooms[].material.absorption or scene.grooms[].material.color, not both")
        return v


class Groom(_Model):
    source: str = Field(
        "builtin:straight", max_length=4096,
        description="'builtin:straight|wavy|curly?strands=..&segments=..&length=..&radius=..&seed=..&"
                    "head_radius=..&tip_radius_scale=..' or 'file:PATH.hair' (relative to the job file).")
    name: str | None = Field(None, min_length=1, max_length=128, description="Optional display name.")
    transform: GroomTransform = Field(default_factory=GroomTransform)
    material: HairMaterial = Field(default_factory=HairMaterial)

    @field_validator("source")
    @classmethod
    def _check_source(cls, v: str) -> str:
        parse_groom_source(v)
        return v


# ---------------------------------------------------------------------------------------------------- meshes
class Mesh(_Model):
    source: str = Field("builtin:sphere", max_length=4096,
                        description="'builtin:sphere' or 'file:PATH.obj' (relative to the job file).")
    name: str | None = Field(None, min_length=1, max_length=128, description="Optional display name.")
    radius: float = Field(1.0, gt=0.0, le=1.0e6, description="Radius of the builtin sphere (ignored for OBJ).")
    center: Vec3 = Field((0.0, 0.0, 0.0), description="Sphere centre; for OBJ meshes a translation.")
    albedo: RGB01 = Field((0.18, 0.18, 0.18), description="Lambert albedo RGB in [0, 1].")

    @field_validator("source")
    @classmethod
    def _check_source(cls, v: str) -> str:
        parse_mesh_source(v)
        return v


# ---------------------------------------------------------------------------------------------------- camera
class Camera(_Model):
    position: Vec3 = Field((0.0, -4.5, 0.6))
    look_at: Vec3 = Field((0.0, 0.0, 0.2))
    up: Vec3 = Field((0.0, 0.0, 1.0), description="Up direction; must not be parallel to the view direction.")
    focal_length_mm: float = Field(40.0, ge=1.0, le=2000.0)
    sensor_width_mm: float = Field(36.0, ge=1.0, le=200.0)

    @field_validator("look_at")
    @classmethod
    def _look_at_differs(cls, v: Any, info: ValidationInfo) -> Any:
        pos = info.data.get("position")
        if pos is not None and _norm(tuple(a - b for a, b in zip(v, pos, strict=True))) < 1e-9:
            raise ValueError(f"look_at must differ from position {list(pos)}")
        return v

    @field_validator("up")
    @classmethod
    def _up_not_parallel(cls, v: Any, info: ValidationInfo) -> Any:
        n = _norm(v)
        if n < 1e-12:
            raise ValueError("up must be a non-zero vector")
        pos, at = info.data.get("position"), info.data.get("look_at")
        if pos is not None and at is not None:
            f = [a - b for a, b in zip(at, pos, strict=True)]
            fn = _norm(tuple(f))
            if fn > 0:
                c = [f[1] * v[2] - f[2] * v[1], f[2] * v[0] - f[0] * v[2], f[0] * v[1] - f[1] * v[0]]
                if _norm(tuple(c)) / (fn * n) < 1e-6:
                    raise ValueError("up must not be parallel to the view direction (look_at - position = "
                                     f"{[round(x, 6) for x in f]})")
        return v


# ---------------------------------------------------------------------------------------------------- lights
class DirectionalLight(_Model):
    # More light types join later as a discriminated union on 'type'.
    type: Literal["directional"] = "directional"
    direction_to_light: Vec3 = Field((1.0, -1.0, 2.0), description="Direction towards the light (non-zero).")
    irradiance: NonNeg | RGBNonNeg = Field(3.0, description="Irradiance at normal incidence: float or RGB, >= 0.")
    angular_radius_deg: float = Field(0.0, ge=0.0, le=45.0, description="Angular radius; 0 = delta light.")

    @field_validator("direction_to_light")
    @classmethod
    def _nonzero(cls, v: Any) -> Any:
        if _norm(v) < 1e-12:
            raise ValueError("direction_to_light must be a non-zero vector")
        return v


# The light list is discriminated by "type"; with one type so far it is the model itself.
Light = DirectionalLight


class Environment(_Model):
    type: Literal["uniform", "latlong"] = "uniform"
    radiance: RGBNonNeg = Field((0.5, 0.5, 0.5), description="Uniform radiance, or multiplier of the lat-long map.")
    file: str | None = Field(None, min_length=1, max_length=4096, validate_default=True,
                             description="HDR lat-long map (relative to the job file); required for 'latlong'.")
    rotation_deg: float = Field(0.0, ge=-360.0, le=360.0, description="Rotation of the map about +z, degrees.")

    @field_validator("file")
    @classmethod
    def _file_for_latlong(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None and info.data.get("type") == "latlong":
            raise ValueError("a file is required when environment.type is 'latlong'")
        return v


class Scene(_Model):
    grooms: list[Groom] = Field(default_factory=list, max_length=64)
    meshes: list[Mesh] = Field(default_factory=list, max_length=64)
    camera: Camera = Field(default_factory=Camera)
    lights: list[Light] = Field(default_factory=lambda: [DirectionalLight()], max_length=16)
    environment: Environment = Field(default_factory=Environment)


# ---------------------------------------------------------------------------------------------------- options
class Geometry(_Model):
    mode: Literal["auto", "dots", "lss", "lss_emulated", "off"] = Field(
        "auto", description="Hair geometry in the BVH: auto, dots (triangles), lss (native linear swept spheres), "
                            "lss_emulated (AABBs + round-cone intersection shader) or off.")
    smooth_tangents: bool = True


class Lod(_Model):
    strand_fraction: float = Field(1.0, gt=0.0, le=1.0,
                                   description="Fraction of strands kept (a prefix of the random strand order).")
    max_strands: int | None = Field(None, ge=1, le=2**31 - 1, description="Upper bound on kept strands per groom.")


class Render(_Model):
    width: int = Field(256, ge=1, le=16384)
    height: int = Field(256, ge=1, le=16384)
    spp: int = Field(16, ge=1, le=1048576)
    max_bounces: int = Field(6, ge=0, le=64)
    max_opaque_bounces: int = Field(2, ge=0, le=64)
    seed: int = Field(1, ge=0, lt=2**32)
    spp_per_batch: int | None = Field(None, ge=1, le=1024,
                                      description="Samples per batch; default gives about 16 batches.")
    aovs: list[AovName] = Field(default_factory=lambda: list(AOV_NAMES), max_length=len(AOV_NAMES))
    clamp: float = Field(0.0, ge=0.0, le=1.0e9, description="Radiance clamp per sample; 0 = off.")

    @field_validator("aovs")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        dup = sorted({a for a in v if v.count(a) > 1})
        if dup:
            raise ValueError(f"duplicate AOV names {dup}")
        return v


class Job(_Model):
    schema_version: Literal[1] = 1
    scene: Scene = Field(default_factory=Scene)
    geometry: Geometry = Field(default_factory=Geometry)
    lod: Lod = Field(default_factory=Lod)
    render: Render = Field(default_factory=Render)


# ---------------------------------------------------------------------------------------------------- errors
class JobError(Exception):
    """A job could not be read or validated. ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str], source: str | None = None):
        self.errors = list(errors)
        self.source = source
        head = f"invalid job {source}" if source else "invalid job"
        super().__init__(f"{head}: {len(self.errors)} error(s)\n" + "\n".join("  " + e for e in self.errors))


def _unwrap(tp: Any) -> list[Any]:
    """Concrete candidate types inside Optional/Union/Annotated/list wrappers."""
    origin = typing.get_origin(tp)
    if origin is Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        out: list[Any] = []
        for a in typing.get_args(tp):
            out += _unwrap(a)
        return out
    return [tp]


def _constraints_text(metadata: list[Any]) -> str | None:
    lo = hi = None
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            lo = f"[{m.ge}"
        elif isinstance(m, annotated_types.Gt):
            lo = f"({m.gt}"
        elif isinstance(m, annotated_types.Le):
            hi = f"{m.le}]"
        elif isinstance(m, annotated_types.Lt):
            hi = f"{m.lt})"
    if lo is None and hi is None:
        return None
    return f"{lo or '(-inf'}, {hi or 'inf)'}"


def _field_range(loc: tuple[Any, ...]) -> str | None:
    """Full allowed range of the numeric field at ``loc`` (e.g. '[1, 16384]'), if known."""
    model: Any = Job
    info = None
    for i, part in enumerate(loc):
        if isinstance(part, int):
            continue
        cands = [c for c in _unwrap(model) if isinstance(c, type) and issubclass(c, BaseModel)]
        if not cands or part not in cands[0].model_fields:
            return None
        info = cands[0].model_fields[part]
        if i == len(loc) - 1:
            return _constraints_text(info.metadata)
        ann = info.annotation
        # step through list[...] element types
        while typing.get_origin(ann) is list or (
                typing.get_origin(ann) in (typing.Union,) and any(typing.get_origin(a) is list
                                                                   for a in typing.get_args(ann))):
            args = [a for a in _unwrap(ann) if typing.get_origin(a) is list] or [ann]
            ann = typing.get_args(args[0])[0]
        model = ann
    return None


def _fmt_value(v: Any) -> str:
    try:
        s = json.dumps(v)
    except (TypeError, ValueError):
        s = repr(v)
    return s if len(s) <= 200 else s[:197] + "..."


_TYPE_ERRORS = {"tuple_type", "float_type", "float_parsing", "int_type", "int_parsing", "list_type", "none_required",
                "string_type", "bool_type"}


def _is_union_tag(part: Any) -> bool:
    # pydantic adds the union member (e.g. 'constrained-float', 'tuple[...]') to the location; field
    # names never contain these characters.
    return isinstance(part, str) and (any(c in part for c in "[-(") or part in ("float", "int", "str", "bool"))


def format_validation_error(err: ValidationError) -> list[str]:
    errors = err.errors(include_url=False)
    for e in errors:
        e["loc"] = tuple(p for p in e["loc"] if not _is_union_tag(p))
    # For unions (e.g. irradiance: float or RGB), keep the error of the member that matched the input's kind.
    def _shadowed(e: dict[str, Any]) -> bool:
        if e["type"] not in _TYPE_ERRORS:
            return False
        n = len(e["loc"])
        return any(o is not e and o["type"] not in _TYPE_ERRORS and o["loc"][:n] == e["loc"] for o in errors)

    errors = [e for e in errors if not _shadowed(e)]
    lines = []
    for e in errors:
        loc = tuple(e["loc"])
        path = ".".join(str(p) for p in loc) or "<job>"
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e["type"] == "extra_forbidden":
            msg = f"unknown field '{loc[-1]}' (extra inputs are not permitted)"
        elif e["type"] in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            rng = _field_range(loc)
            if rng:
                msg += f"; allowed range {rng}"
        lines.append(f"{path}: {msg} (got {_fmt_value(e.get('input'))})")
    return lines


def validate_job(data: Any, source: str | None = None) -> Job:
    try:
        return Job.model_validate(data)
    except ValidationError as err:
        raise JobError(format_validation_error(err), source) from None


def load_job(path: str | Path) -> Job:
    """Read and validate a job file; raises JobError naming each bad field, its value and the allowed range."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise JobError([f"<file>: cannot read job file: {e.strerror or e}"], str(p)) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise JobError([f"<json>: {e.msg} at line {e.lineno} column {e.colno}"], str(p)) from None
    return validate_job(data, str(p))


def job_json_schema() -> dict[str, Any]:
    schema = Job.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "hairlook job"
    return schema


def job_json_schema_text() -> str:
    return json.dumps(job_json_schema(), indent=2, sort_keys=True) + "\n"
