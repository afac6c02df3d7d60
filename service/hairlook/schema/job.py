"""The hairlook job schema: the one contract shared by the CLI, the service and the C++ renderer.

A job file is JSON. Relative file paths inside it (``file:...`` sources, environment maps) are
resolved relative to the directory of the job file. Every field has a default and a range, and
unknown keys are rejected everywhere.

Jobs may come from strangers, so reading one is strict and bounded (``read_job_json`` / ``parse_job_json``): the
file is a regular file of at most ``max_job_bytes`` (checked before it is read), UTF-8, strict JSON (no NaN or
Infinity, no duplicate keys, integers of at most 64 digits, nesting at most ``MAX_JSON_DEPTH`` deep), and each
problem is one JobError line naming the file. Booleans and integers are strict (``true`` is not 1, ``"yes"`` is not
true, ``2.0`` is not an integer); numbers for float fields may be integers. At most ``MAX_ERRORS`` error lines
are kept.
"""

from __future__ import annotations

import copy
import json
import math
import os
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Strict,
    StrictBool,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from hairlook.schema.limits import Budget, InputRefused, read_limited
from hairlook.schema.sources import parse_groom_source, parse_mesh_source

SCHEMA_VERSION = 1

# The AOVs a job writes unless it says otherwise; ALL_AOVS adds the ones it must ask for (sample_count: the samples
# each pixel took, which render.adaptive makes differ; normal_mean: the first-hit normal averaged over the pixel's
# samples, the denoiser's normal guide, where N is the normal at the pixel's centre).
AOV_NAMES = ("albedo", "specular_albedo", "N", "roughness", "Z", "hair.primitive_id", "hair.model_id")
ALL_AOVS = (*AOV_NAMES, "sample_count", "normal_mean")
AovName = Literal["albedo", "specular_albedo", "N", "roughness", "Z", "hair.primitive_id", "hair.model_id",
                  "sample_count", "normal_mean"]


def _exactly_one(v: Any) -> Any:
    if type(v) is not int or v != 1:
        raise ValueError("schema_version must be the integer 1")
    return v


# Strict scalars: an integer field takes JSON integers only (not true, 2.0 or "2"), a boolean field true / false
# only, a float field any JSON number (integers included) but not booleans or strings.
SInt = Annotated[int, Strict()]
SFloat = Annotated[float, Strict()]
SBool = StrictBool

# Scalars / vectors. Coordinates are finite and bounded so that float32 stays meaningful.
Coord = Annotated[float, Strict(), Field(ge=-1.0e6, le=1.0e6, allow_inf_nan=False)]
NonNeg = Annotated[float, Strict(), Field(ge=0.0, le=1.0e6, allow_inf_nan=False)]
Unit01 = Annotated[float, Strict(), Field(ge=0.0, le=1.0, allow_inf_nan=False)]
ColorComp = Annotated[float, Strict(), Field(gt=0.0, le=1.0, allow_inf_nan=False)]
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
    scale: SFloat = Field(1.0, gt=0.0, le=1.0e6, description="Uniform scale of positions and radii, > 0.")


class HairMaterial(_Model):
    model: Literal["far_field", "chiang"] = Field(
        "far_field", description="Hair BSDF: 'far_field' (RTXCR-style far-field) or 'chiang' (Chiang 2016).")
    melanin: SFloat = Field(0.5, ge=0.0, lt=1.0, description="Melanin concentration in [0, 1).")
    melanin_redness: SFloat = Field(0.0, ge=0.0, le=1.0, description="Fraction of pheomelanin in [0, 1].")
    absorption: RGBNonNeg | None = Field(
        None, description="Absorption coefficient sigma_a (RGB, >= 0, per unit fibre radius); overrides melanin.")
    color: tuple[ColorComp, ColorComp, ColorComp] | None = Field(
        None, description="Desired fibre colour (RGB in (0, 1]); sigma_a from Chiang 2016's colour fit. "
                          "Mutually exclusive with 'absorption'.")
    longitudinal_roughness: SFloat = Field(0.3, ge=0.01, le=1.0, description="beta_m in [0.01, 1].")
    azimuthal_roughness: SFloat = Field(0.3, ge=0.01, le=1.0, description="beta_n in [0.01, 1].")
    cuticle_tilt_deg: SFloat = Field(2.0, ge=-10.0, le=10.0, description="Cuticle scale tilt alpha in degrees.")
    ior: SFloat = Field(1.55, ge=1.0, le=3.0, description="Index of refraction of the fibre.")
    r_mult: SFloat = Field(1.0, ge=0.0, le=10.0, description="R lobe multiplier; values other than 1 are non-physical.")
    tt_mult: SFloat = Field(1.0, ge=0.0, le=10.0, description="TT lobe multiplier; values other than 1 are non-physical.")
    trt_mult: SFloat = Field(1.0, ge=0.0, le=10.0,
                             description="TRT lobe multiplier; values other than 1 are non-physical.")
    # Lookdev controls (evaluated per strand at hit time by shaders/hair_material.glsl).
    melanin_randomize: SFloat = Field(
        0.0, ge=0.0, le=1.0,
        description="Per-strand relative jitter of the melanin pigment amount in [0, 1]: each strand's "
                    "-ln(1 - melanin) is scaled by a factor uniform in [1 - r, 1 + r], seeded by the strand "
                    "and groom index (reproducible; independent of render.seed). Ignored with 'absorption' or "
                    "'color' (they replace melanin).")
    roughness_randomize: SFloat = Field(
        0.0, ge=0.0, le=1.0,
        description="Per-strand relative jitter of both roughnesses in [0, 1]: beta_m and beta_n are scaled by "
                    "one factor uniform in [1 - r, 1 + r] per strand, clamped to [0.01, 1].")
    tip_melanin: SFloat | None = Field(
        None, ge=0.0, lt=1.0,
        description="Melanin concentration at the tip in [0, 1): the concentration blends linearly from "
                    "'melanin' at the root (strand parameter 0) to this at the tip (1). None: uniform. Ignored "
                    "with 'absorption' or 'color'.")
    tint: RGB01 = Field(
        (1.0, 1.0, 1.0),
        description="Dye colour RGB in [0, 1] (white = none), physical: its absorption from Chiang 2016's colour "
                    "fit (components clamped to >= 0.001) is added to sigma_a, so it darkens roughly like a "
                    "multiplier of the multiple-scattering colour. Not randomised; works with every colouring.")
    coat: SFloat = Field(
        0.0, ge=0.0, le=1.0,
        description="Shiny fur coat in [0, 1]: the primary reflection (R lobe) uses longitudinal roughness "
                    "beta_m * (1 - coat) (not below min(beta_m, 0.01)); the other lobes keep beta_m. "
                    "Energy-neutral.")

    @field_validator("color")
    @classmethod
    def _color_xor_absorption(cls, v: Any, info: ValidationInfo) -> Any:
        if v is not None and info.data.get("absorption") is not None:
            raise ValueError("'color' and 'absorption' are mutually exclusive: give either "
                             "scene.grooms[].material.absorption or scene.grooms[].material.color, not both")
        return v


class GroomLod(_Model):
    strand_fraction: SFloat | None = Field(None, gt=0.0, le=1.0,
                                           description="Overrides lod.strand_fraction for this groom.")
    max_strands: SInt | None = Field(None, ge=1, le=2**31 - 1, description="Overrides lod.max_strands for this groom.")


class Groom(_Model):
    source: str = Field(
        "builtin:straight", max_length=4096,
        description="'builtin:straight|wavy|curly?strands=..&segments=..&length=..&radius=..&seed=..&"
                    "head_radius=..&tip_radius_scale=..', 'file:PATH.hair[?max_points=N]' (Cem Yuksel) or "
                    "'file:PATH.usd|usda|usdc|usdz[?prim=/Root/Hair&tolerance=T&max_subdiv=K&width=W&"
                    "max_points=N]' (USD BasisCurves); paths relative to the job file.")
    name: str | None = Field(None, min_length=1, max_length=128, description="Optional display name.")
    transform: GroomTransform = Field(default_factory=GroomTransform)
    material: HairMaterial = Field(default_factory=HairMaterial)
    skin_to: SInt | None = Field(None, ge=0, lt=64,
                                 description="Index into scene.meshes: bind every strand root to the nearest "
                                            "triangle of that mesh (skinning).")
    lod: GroomLod | None = Field(None, description="Per-groom overrides of the job's lod settings.")

    @field_validator("source")
    @classmethod
    def _check_source(cls, v: str) -> str:
        parse_groom_source(v)
        return v


# ---------------------------------------------------------------------------------------------------- meshes
PosScale = Annotated[float, Strict(), Field(gt=0.0, le=1.0e6, allow_inf_nan=False)]
Time = Annotated[float, Strict(), Field(ge=-1.0e6, le=1.0e6, allow_inf_nan=False)]


class Keyframe(_Model):
    time: Time = Field(description="Time of the key (render.time selects the frame; linear interpolation, "
                                   "clamped outside the first and last key).")
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Translation applied last.")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0),
                             description="XYZ Euler angles in degrees about the pivot: R = Rz @ Ry @ Rx (x first). "
                                         "Angles interpolate linearly, so 0 -> 360 is a full turn.")
    scale: PosScale | tuple[PosScale, PosScale, PosScale] = Field(
        1.0, description="Scale about the pivot (uniform or per axis), applied before the rotation.")


class Bend(_Model):
    axis: Vec3 = Field((1.0, 0.0, 0.0), description="Rotation axis of the bend (through the pivot).")
    angle_deg: SFloat = Field(30.0, ge=-360.0, le=360.0, allow_inf_nan=False,
                              description="Rotation at the far end of the mesh along 'direction'.")
    direction: Vec3 = Field((0.0, 0.0, 1.0),
                            description="Spine: a vertex at distance s along it from the pivot rotates by "
                                        "angle_deg * clamp(s / s_max, 0, 1), s_max the largest such s of the mesh.")

    @field_validator("axis", "direction")
    @classmethod
    def _nonzero(cls, v: Any) -> Any:
        if _norm(v) < 1e-12:
            raise ValueError("must be a non-zero vector")
        return v


class MeshAnimation(_Model):
    pivot: Vec3 | None = Field(None, description="Centre of rotation, scale and bend; default the mesh's center.")
    keyframes: list[Keyframe] | None = Field(None, min_length=1, max_length=10000,
                                             description="Rigid (plus scale) keys, strictly increasing times.")
    bend: Bend | None = Field(None, description="A static bend (pose); exclusive with keyframes.")

    @field_validator("keyframes")
    @classmethod
    def _increasing(cls, v: Any) -> Any:
        if v is not None:
            times = [k.time for k in v]
            if any(b <= a for a, b in zip(times, times[1:], strict=False)):
                raise ValueError(f"keyframe times must be strictly increasing (got {times[:20]})")
        return v

    @model_validator(mode="after")
    def _exclusive(self) -> MeshAnimation:
        if (self.keyframes is None) == (self.bend is None):
            raise ValueError("an animation needs exactly one of 'keyframes' and 'bend'")
        return self


class Mesh(_Model):
    source: str = Field("builtin:sphere", max_length=4096,
                        description="'builtin:sphere', 'file:PATH.obj' or 'file:PATH.usd|usda|usdc|usdz"
                                    "[?prim=/Root/Head&max_points=N]' (USD Mesh); relative to the job file.")
    name: str | None = Field(None, min_length=1, max_length=128, description="Optional display name.")
    radius: SFloat = Field(1.0, gt=0.0, le=1.0e6, description="Radius of the builtin sphere (ignored for files).")
    center: Vec3 = Field((0.0, 0.0, 0.0), description="Sphere centre; for file meshes a translation.")
    albedo: RGB01 = Field((0.18, 0.18, 0.18), description="Lambert albedo RGB in [0, 1].")
    animation: MeshAnimation | None = Field(None, description="Deformation evaluated at render.time.")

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
    focal_length_mm: SFloat = Field(40.0, ge=1.0, le=2000.0)
    sensor_width_mm: SFloat = Field(36.0, ge=1.0, le=200.0)

    @field_validator("look_at")
    @classmethod
    def _look_at_differs(cls, v: Any, info: ValidationInfo) -> Any:
        pos = info.data.get("position")
        if pos is not None and _norm(tuple(a - b for a, b in zip(v, pos, strict=True))) < 1e-9:
            raise ValueError(f"look_at must differ from position {list(pos)} (a rect light given neither "
                             "direction nor look_at aims at scene.camera.look_at)")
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
# Units are Blender Cycles' (world units are metres), converted to radiometric quantities in prepare
# (hairlook.prepare.pipeline._write_scene, with the helpers below); measured against Cycles 5.0 (the job
# documentation, docs/JOBS.md, lists the measurements).
MAX_LIGHTS = 16
LIGHT_TYPES = ("directional", "sphere", "rect")
RIG_ROLES = ("key", "fill", "rim")
DEFAULT_LIGHT_POWER = 100.0      # W, a sphere or rect light given neither power nor radiance

Power = Annotated[float, Strict(), Field(ge=0.0, le=1.0e12, allow_inf_nan=False)]
RGBPower = tuple[Power, Power, Power]
LightSize = Annotated[float, Strict(), Field(gt=0.0, le=1.0e6, allow_inf_nan=False)]

_NAME_DOC = "Optional display name (at most 64 characters)."
_RIG_DOC = ("The rig role ('key', 'fill', 'rim') of a light made by scene.rig; set only by the rig's expansion. "
            "Every light with a role is dropped and made again from scene.rig whenever the job is validated.")
_POWER_DOC = ("Emitted power in W (Blender's light 'Power'), float or RGB, >= 0. Exclusive with 'radiance'; with "
              f"neither, {DEFAULT_LIGHT_POWER:g} W.")


def sphere_radiance(power: float, radius: float) -> float:
    """Radiance (W m^-2 sr^-1) of a sphere light of ``power`` W and ``radius`` > 0: P / (4 pi^2 r^2), the flux of a
    sphere of radiance L being 4 pi^2 r^2 L (Cycles' point light with a radius, soft falloff off)."""
    return power / (4.0 * math.pi ** 2 * radius * radius)


def point_intensity(power: float) -> float:
    """Radiant intensity (W/sr) of a point light (radius 0) of ``power`` W: P / (4 pi) (Cycles)."""
    return power / (4.0 * math.pi)


def rect_radiance(power: float, width: float, height: float) -> float:
    """Radiance (W m^-2 sr^-1) of each emitting face of a rect light of ``power`` W: P / (pi w h), the flux of one
    Lambertian face of radiance L being pi A L (Cycles' area light; measured, not P / (4 A))."""
    return power / (math.pi * width * height)


def rect_irradiance_factor(width: float, height: float, distance: float) -> float:
    """E / L on the axis of a w x h Lambertian rectangle at ``distance``, on a receiver facing it:
    2 [x / sqrt(1 + x^2) atan(y / sqrt(1 + x^2)) + y / sqrt(1 + y^2) atan(x / sqrt(1 + y^2))] with x = w / (2 d),
    y = h / (2 d) (four corner form factors; tends to the inverse-square law A / d^2 far away)."""
    x, y = width / (2.0 * distance), height / (2.0 * distance)
    sx, sy = math.sqrt(1.0 + x * x), math.sqrt(1.0 + y * y)
    return 2.0 * (x / sx * math.atan(y / sx) + y / sy * math.atan(x / sy))


def _sub(a: Any, b: Any) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: Any, b: Any) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v: Any) -> tuple[float, float, float]:
    n = _norm(v)
    return (v[0] / n, v[1] / n, v[2] / n)


def _parallel(a: Any, b: Any) -> bool:
    """Whether non-zero ``a`` and ``b`` are parallel (or anti-parallel) within 1e-6 (the camera's own test)."""
    return _norm(_cross(a, b)) / (_norm(a) * _norm(b)) < 1e-6


def _rounded(v: Any) -> list[float]:
    return [round(float(x), 6) for x in v]


class DirectionalLight(_Model):
    type: Literal["directional"] = Field("directional", description="A distant light (Blender's sun); the "
                                                                    "default when 'type' is left out.")
    direction_to_light: Vec3 = Field((1.0, -1.0, 2.0), description="Direction towards the light (non-zero).")
    irradiance: NonNeg | RGBNonNeg = Field(
        3.0, description="Irradiance at normal incidence in W/m^2 (Blender's sun 'Strength'): float or RGB, >= 0.")
    angular_radius_deg: SFloat = Field(0.0, ge=0.0, le=45.0, description="Angular radius; 0 = delta light.")
    name: str | None = Field(None, min_length=1, max_length=64, description=_NAME_DOC)
    rig: Literal["key", "fill", "rim"] | None = Field(None, description=_RIG_DOC)

    @field_validator("direction_to_light")
    @classmethod
    def _nonzero(cls, v: Any) -> Any:
        if _norm(v) < 1e-12:
            raise ValueError("direction_to_light must be a non-zero vector")
        return v


def _power_xor_radiance(v: Any, info: ValidationInfo) -> Any:
    if v is not None and info.data.get("power") is not None:
        raise ValueError(f"'power' and 'radiance' are mutually exclusive: give either power or radiance, not "
                         f"both (power is {_fmt_value(info.data['power'])})")
    return v


class SphereLight(_Model):
    type: Literal["sphere"] = Field(description="A sphere light (Blender's point light with a radius; radius 0: "
                                                "a point light).")
    position: Vec3 = Field((2.0, -2.0, 2.0), description="Centre, world coordinates (metres).")
    radius: SFloat = Field(0.1, ge=0.0, le=1.0e6, allow_inf_nan=False,
                           description="Radius in metres, >= 0; 0 = a point light (then only 'power' is allowed).")
    power: Power | RGBPower | None = Field(
        None, description=_POWER_DOC + " Radiance P / (4 pi^2 r^2); radius 0: intensity P / (4 pi) W/sr.")
    radiance: Power | RGBPower | None = Field(
        None, description="Emitted radiance in W m^-2 sr^-1 (float or RGB, >= 0) instead of 'power'; needs "
                          "radius > 0.")
    name: str | None = Field(None, min_length=1, max_length=64, description=_NAME_DOC)
    rig: Literal["key", "fill", "rim"] | None = Field(None, description=_RIG_DOC)

    @field_validator("radiance")
    @classmethod
    def _radiance(cls, v: Any, info: ValidationInfo) -> Any:
        v = _power_xor_radiance(v, info)
        if v is not None and info.data.get("radius") == 0.0:
            raise ValueError("radiance needs radius > 0 (a point light, radius 0, has no surface to be bright: "
                             "give its power in W)")
        return v

    @model_validator(mode="after")
    def _default_power(self) -> SphereLight:
        if self.power is None and self.radiance is None:
            self.power = DEFAULT_LIGHT_POWER
        return self


class RectLight(_Model):
    type: Literal["rect"] = Field(description="A rectangular area light (Blender's area light, shape "
                                              "'Rectangle').")
    position: Vec3 = Field((-2.0, -2.0, 2.0), description="Centre, world coordinates (metres).")
    direction: Vec3 | None = Field(
        None, description="The way the emitting face looks (its normal; non-zero). Exclusive with 'look_at'; "
                          "with neither, the light aims at scene.camera.look_at.")
    look_at: Vec3 | None = Field(
        None, description="A point the emitting face aims at (not the position). Exclusive with 'direction'.")
    up: Vec3 = Field((0.0, 0.0, 1.0), validate_default=True,
                     description="Orients the rectangle: its height runs along 'up' projected onto its plane, its "
                                 "width across; must not be parallel to the facing direction.")
    size: tuple[LightSize, LightSize] = Field((1.0, 1.0), description="[width, height] in metres, each in "
                                                                      "(0, 1e6].")
    two_sided: SBool = Field(False, description="Both faces emit the same radiance (the back face looks the "
                                                "opposite way), as a Cycles emissive mesh does; 'power' is per "
                                                "face. false: the back is dark (Blender's area light).")
    power: Power | RGBPower | None = Field(None, description=_POWER_DOC + " Radiance P / (pi w h) per face.")
    radiance: Power | RGBPower | None = Field(
        None, description="Emitted radiance in W m^-2 sr^-1 (float or RGB, >= 0) instead of 'power'.")
    name: str | None = Field(None, min_length=1, max_length=64, description=_NAME_DOC)
    rig: Literal["key", "fill", "rim"] | None = Field(None, description=_RIG_DOC)

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v: Any) -> Any:
        if v is not None and _norm(v) < 1e-12:
            raise ValueError("direction must be a non-zero vector")
        return v

    @field_validator("look_at")
    @classmethod
    def _look_at(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return v
        if info.data.get("direction") is not None:
            raise ValueError(f"'direction' and 'look_at' are mutually exclusive: give either direction (got "
                             f"{_fmt_value(list(info.data['direction']))}) or look_at, not both")
        pos = info.data.get("position")
        if pos is not None and _norm(_sub(v, pos)) < 1e-9:
            raise ValueError(f"look_at must differ from position {list(pos)} (a rect light given neither "
                             "direction nor look_at aims at scene.camera.look_at)")
        return v

    @field_validator("up")
    @classmethod
    def _up(cls, v: Any, info: ValidationInfo) -> Any:
        if _norm(v) < 1e-12:
            raise ValueError("up must be a non-zero vector")
        facing = _facing(info.data.get("position"), info.data.get("direction"), info.data.get("look_at"))
        if facing is not None and _parallel(v, facing):
            raise ValueError(f"up must not be parallel to the facing direction {_rounded(_unit(facing))} (give "
                             "another up)")
        return v

    @field_validator("radiance")
    @classmethod
    def _radiance(cls, v: Any, info: ValidationInfo) -> Any:
        return _power_xor_radiance(v, info)

    @model_validator(mode="after")
    def _default_power(self) -> RectLight:
        if self.power is None and self.radiance is None:
            self.power = DEFAULT_LIGHT_POWER
        return self

    def facing(self) -> tuple[float, float, float]:
        """Unit normal of the emitting face (world)."""
        f = _facing(self.position, self.direction, self.look_at)
        if f is None:
            raise ValueError("a rect light without 'direction' or 'look_at' (validate it inside a scene)")
        return _unit(f)


def _facing(position: Any, direction: Any, look_at: Any) -> tuple[float, float, float] | None:
    if direction is not None:
        return tuple(direction)   # type: ignore[return-value]
    if look_at is not None and position is not None:
        f = _sub(look_at, position)
        return f if _norm(f) >= 1e-9 else None
    return None


def _light_tag(v: Any) -> str | None:
    """The union member of a light: its 'type', 'directional' when left out; None (an error naming the type)
    for anything else."""
    if isinstance(v, dict):
        t = v.get("type", "directional")
        return t if isinstance(t, str) and t in LIGHT_TYPES else None
    t = getattr(v, "type", None)
    return t if t in LIGHT_TYPES else "directional"


# The light list is discriminated by "type" (left out: "directional", as before there were other types).
Light = Annotated[
    Annotated[DirectionalLight, Tag("directional")] | Annotated[SphereLight, Tag("sphere")]
    | Annotated[RectLight, Tag("rect")],
    Discriminator(_light_tag, custom_error_type="light_type",
                  custom_error_message="unknown light type; allowed: 'directional' (the default), 'sphere', "
                                       "'rect'")]
AnyLight = DirectionalLight | SphereLight | RectLight


class Environment(_Model):
    type: Literal["uniform", "latlong"] = "uniform"
    radiance: RGBNonNeg = Field((0.5, 0.5, 0.5),
                                description="Uniform radiance (W m^-2 sr^-1), or multiplier of the lat-long map "
                                            "(Blender's Background 'Strength').")
    file: str | None = Field(None, min_length=1, max_length=4096, validate_default=True,
                             description="HDR lat-long map (relative to the job file); required for 'latlong'.")
    rotation_deg: SFloat = Field(0.0, ge=-360.0, le=360.0, description="Rotation of the map about +z, degrees.")

    @field_validator("file")
    @classmethod
    def _file_for_latlong(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None and info.data.get("type") == "latlong":
            raise ValueError("a file is required when environment.type is 'latlong'")
        return v


# ---------------------------------------------------------------------------------------------------- lookdev rig
RIG_KEY_IRRADIANCE = 3.0   # W/m^2 at the subject from the key per unit strength (the default directional light's)
# role: (azimuth deg about camera.up from the camera's side, elevation deg above the plane normal to camera.up,
#        width / d, height / d), d the camera's distance from its look_at; every rig light sits at distance d.
RIG_LAYOUT: dict[str, tuple[float, float, float, float]] = {
    "key": (45.0, 30.0, 0.5, 0.5),
    "fill": (-60.0, 10.0, 1.0, 1.0),
    "rim": (180.0, 35.0, 0.15, 0.6),
}


class Rig(_Model):
    preset: Literal["studio", "hdri"] = Field(
        "studio", description="studio: key, fill and rim rect lights placed from the camera; hdri: the "
                              "environment map lights the scene (scene.environment.type must be 'latlong'), plus "
                              "the rim when 'rim'.")
    strength: SFloat = Field(1.0, gt=0.0, le=1000.0,
                             description=f"Scales the rig: the key gives {RIG_KEY_IRRADIANCE:g} W/m^2 x strength "
                                         "at the subject (camera.look_at).")
    rotation_deg: SFloat = Field(0.0, ge=-360.0, le=360.0,
                                 description="Azimuth of the whole rig about camera.up around camera.look_at, "
                                             "degrees (right-handed); what a turntable with orbit 'rig' turns.")
    rim: SBool = Field(True, description="Add the rim light (a narrow strip behind the subject).")
    fill_ratio: SFloat = Field(0.25, ge=0.0, le=10.0,
                               description="Irradiance of the fill at the subject over the key's (studio); 0: no "
                                           "fill light.")
    rim_ratio: SFloat = Field(1.5, ge=0.0, le=10.0,
                              description="Irradiance of the rim at the subject over the key's; 0: no rim light.")


def _rig_roles(rig: Rig) -> list[tuple[str, float]]:
    """(role, irradiance at the subject) of the lights the rig makes."""
    key = RIG_KEY_IRRADIANCE * rig.strength
    roles = []
    if rig.preset == "studio":
        roles.append(("key", key))
        if rig.fill_ratio > 0:
            roles.append(("fill", key * rig.fill_ratio))
    if rig.rim and rig.rim_ratio > 0:
        roles.append(("rim", key * rig.rim_ratio))
    return roles


def rig_lights(rig: Rig, camera: Camera) -> list[RectLight]:
    """The rect lights of ``rig`` for ``camera``, in the job's own terms. Subject S = camera.look_at, d = |camera
    position - S|, u = camera.up (unit), h = the camera's direction from S with its u part removed (unit). A light
    of azimuth a and elevation e sits at S + d (cos e R_u(a + rotation_deg) h + sin e u) and looks at S (up = the
    camera's up); its power gives irradiance E at S on a surface facing it: P = pi w h E / F(w, h, d), the
    verified rect convention L = P / (pi w h) times the on-axis factor F = rect_irradiance_factor (w h / d^2 far
    away). Raises ValueError naming the light when one cannot be placed."""
    s = camera.look_at
    offset = _sub(camera.position, s)
    d = _norm(offset)
    u = _unit(camera.up)
    v = _unit(offset)
    along = sum(a * b for a, b in zip(v, u, strict=True))
    h = _unit(tuple(v[i] - along * u[i] for i in range(3)))
    out = []
    for role, irradiance in _rig_roles(rig):
        az, el, wf, hf = RIG_LAYOUT[role]
        t = math.radians(az + rig.rotation_deg)
        c, sn = math.cos(t), math.sin(t)
        # Rodrigues about u (h is perpendicular to u)
        hu = _cross(u, h)
        ring = tuple(h[i] * c + hu[i] * sn for i in range(3))
        ce, se = math.cos(math.radians(el)), math.sin(math.radians(el))
        pos = [round(s[i] + d * (ce * ring[i] + se * u[i]), 9) + 0.0 for i in range(3)]
        w, hh = wf * d, hf * d
        power = math.pi * w * hh * irradiance / rect_irradiance_factor(w, hh, d)
        try:
            out.append(RectLight.model_validate({
                "type": "rect", "position": pos, "look_at": list(s), "up": list(camera.up), "size": [w, hh],
                "power": power, "name": f"rig {role}", "rig": role}))
        except ValidationError as e:
            first = e.errors(include_url=False)[0]
            where = ".".join(str(p) for p in first["loc"])
            raise ValueError(f"the rig's {role} light cannot be placed (camera distance {d:.6g}): its {where} "
                             f"{_fmt_value(first.get('input'))}: {first['msg']}") from None
    return out


def _plain_vec3(v: Any) -> bool:
    return (isinstance(v, list | tuple) and len(v) == 3
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v))


class Scene(_Model):
    meshes: list[Mesh] = Field(default_factory=list, max_length=64)
    grooms: list[Groom] = Field(default_factory=list, max_length=64)
    camera: Camera = Field(default_factory=Camera)
    lights: list[Light] = Field(
        default_factory=lambda: [DirectionalLight()], max_length=MAX_LIGHTS,
        description=f"At most {MAX_LIGHTS} lights, the rig's included. Left out: one directional light, or none "
                    "when scene.rig is given. Lights with 'rig' set are the rig's: dropped and made again from "
                    "scene.rig on every validation, so a validated job lists exactly the lights rendered.")
    environment: Environment = Field(default_factory=Environment)
    rig: Rig | None = Field(
        None, description="A lookdev light rig, expanded into rect lights appended to scene.lights (each with "
                          "'rig' set to its role and named 'rig <role>').")

    @model_validator(mode="before")
    @classmethod
    def _light_defaults(cls, data: Any) -> Any:
        """Defaults that depend on other scene fields: no default directional light beside a rig, and a rect light
        with neither 'direction' nor 'look_at' aims at camera.look_at (written into the validated job)."""
        if not isinstance(data, dict):
            return data
        if data.get("rig") is not None and "lights" not in data:
            data = {**data, "lights": []}
        lights = data.get("lights")
        if not isinstance(lights, list):
            return data
        camera = data.get("camera", {})
        target = camera.get("look_at", Camera.model_fields["look_at"].default) if isinstance(camera, dict) else None
        if not _plain_vec3(target):
            return data   # the camera's own error is reported
        filled = []
        for light in lights:
            if (isinstance(light, dict) and light.get("type") == "rect" and light.get("direction") is None
                    and light.get("look_at") is None):
                light = {**light, "look_at": list(target)}
                light.pop("direction", None)
            filled.append(light)
        return {**data, "lights": filled}

    @field_validator("grooms")
    @classmethod
    def _skin_targets(cls, v: Any, info: ValidationInfo) -> Any:
        meshes = info.data.get("meshes")
        if meshes is None:
            return v
        for i, g in enumerate(v):
            if g.skin_to is not None and g.skin_to >= len(meshes):
                raise ValueError(f"grooms[{i}].skin_to = {g.skin_to} but the scene has {len(meshes)} mesh(es)")
        return v

    @field_validator("rig")
    @classmethod
    def _check_rig(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return v
        env = info.data.get("environment")
        if v.preset == "hdri" and env is not None and env.type != "latlong":
            raise ValueError(f"preset 'hdri' lights the scene with an environment map: scene.environment.type must "
                             f"be 'latlong' (got {env.type!r}; give scene.environment.file), or use preset "
                             "'studio'")
        camera, lights = info.data.get("camera"), info.data.get("lights")
        if camera is None:
            return v
        made = rig_lights(v, camera)
        if lights is not None:
            own = sum(1 for light in lights if light.rig is None)
            if own + len(made) > MAX_LIGHTS:
                raise ValueError(f"the {v.preset} rig adds {len(made)} light(s) to the {own} of scene.lights: "
                                 f"{own + len(made)} in all, more than the {MAX_LIGHTS} allowed")
        return v

    @model_validator(mode="after")
    def _expand_rig(self) -> Scene:
        lights: list[AnyLight] = [light for light in self.lights if light.rig is None]
        if self.rig is not None:
            lights += rig_lights(self.rig, self.camera)
        self.lights = lights
        return self


# ---------------------------------------------------------------------------------------------------- options
class Geometry(_Model):
    mode: Literal["auto", "dots", "lss", "lss_emulated", "off"] = Field(
        "auto", description="Hair geometry in the BVH: auto, dots (triangles), lss (native linear swept spheres), "
                            "lss_emulated (AABBs + round-cone intersection shader) or off.")
    smooth_tangents: SBool = True
    segment_order: Literal["auto", "sah", "morton", "strand", "random"] = Field(
        "auto", description="Order of the BVH build input (lavapipe splits the input index range in the middle): "
                            "sah (count-median splits, SAH-chosen axes; about 0.6 us per segment with the native "
                            "order library, 13 us without), morton (3-D Morton codes), strand (as emitted), random, "
                            "or auto: sah (without the native library: up to 1,000,000 boxes per groom, morton "
                            "above).")
    segments_per_box: SInt = Field(
        1, ge=1, le=8, description="lss_emulated: consecutive segments of one strand per BLAS box (the intersection "
                                   "shader tests each); fewer boxes, smaller and faster-to-build BLAS.")
    boxes_per_segment: SInt = Field(
        1, ge=1, le=4, description="lss_emulated: boxes per segment, split along it (tighter boxes for long "
                                   "diagonal segments, a bigger BLAS). Not with segments_per_box > 1.")
    end_caps: Literal["chained", "none"] = Field(
        "chained", description="Shape of lss and lss_emulated strands (the native API's end-caps modes, rendered "
                               "alike by both): chained (every strand vertex's sphere once: joints closed, both "
                               "strand ends rounded; the round cones as rendered before this option existed) or "
                               "none (open cones only: a ray meeting only a cap sphere misses, the outer side of "
                               "a bend shows a thin gap; no cost either way).")

    @model_validator(mode="after")
    def _one_box_grouping(self) -> Geometry:
        if self.segments_per_box > 1 and self.boxes_per_segment > 1:
            raise ValueError(f"segments_per_box {self.segments_per_box} and boxes_per_segment "
                             f"{self.boxes_per_segment}: at most one of them may be above 1")
        return self


class Lod(_Model):
    strand_fraction: SFloat = Field(1.0, gt=0.0, le=1.0,
                                    description="Fraction of strands kept (a prefix of the random strand order).")
    max_strands: SInt | None = Field(None, ge=1, le=2**31 - 1, description="Upper bound on kept strands per groom.")
    thickness_compensation: SBool = Field(
        True, description="Scale the radius of kept strands by (strands available / strands kept), at most "
                          "max_radius_scale, so projected coverage stays about constant.")
    max_radius_scale: SFloat = Field(8.0, ge=1.0, le=1000.0, description="Upper bound of the compensation scale.")
    segment_budget: SInt | None = Field(
        2_000_000, ge=1, le=2**32 - 1,
        description="Live segments of all grooms together per frame, split by projected screen area; null = none.")
    offscreen_strand_divisor: SFloat = Field(
        4.0, ge=1.0, le=1.0e6, description="Grooms outside the view frustum keep this many times fewer strands.")
    vertex_skip: SBool = Field(False, description="Drop every other vertex of distant grooms (root and tip kept).")
    vertex_skip_distance: SFloat = Field(
        10.0, gt=0.0, le=1.0e9,
        description="A groom is distant when the camera is at least this far from its bounding box.")
    degenerate_mode: Literal["rebuild", "zero_radius"] = Field(
        "rebuild", description="rebuild: dropped strands are removed; zero_radius: every strand is emitted and "
                               "the vertices of dropped strands get radius 0 (same topology for every LOD).")
    cull_hidden: SBool = Field(True, description="Drop strands lying entirely inside an opaque, unanimated "
                                                "builtin sphere.")


class Adaptive(_Model):
    """Adaptive sampling (Cycles' scheme): after each batch, a pixel whose noise estimate and its four neighbours'
    are below the threshold, after at least min_spp samples, takes no more samples; render.spp is the cap."""
    noise_threshold: SFloat = Field(
        0.01, ge=0.0, le=1.0, allow_inf_nan=False,
        description="Per-pixel noise estimate to stop at: the two-buffer estimate (the mean of all samples I against "
                    "the mean of the even-indexed ones A: (|I.r - A.r| + |I.g - A.g| + |I.b - A.b|) / (1e-4 + "
                    "sqrt(I.r + I.g + I.b))), as Cycles'. 0 keeps every pixel sampling (the uniform render, bit for "
                    "bit). Cycles' default is 0.01.")
    min_spp: SInt = Field(16, ge=2, le=1048576,
                          description="Samples every pixel takes before it may stop (the estimate needs a few).")


class Render(_Model):
    width: SInt = Field(256, ge=1, le=16384)
    height: SInt = Field(256, ge=1, le=16384)
    spp: SInt = Field(16, ge=1, le=1048576)
    max_bounces: SInt = Field(6, ge=0, le=64)
    max_opaque_bounces: SInt = Field(2, ge=0, le=64)
    seed: SInt = Field(1, ge=0, lt=2**32)
    spp_per_batch: SInt | None = Field(None, ge=1, le=1024,
                                       description="Samples per batch (one progress step each); default: about "
                                                  "16 batches of at least 2^18 pixel samples each.")
    aovs: list[AovName] = Field(default_factory=lambda: list(AOV_NAMES), max_length=len(ALL_AOVS))
    clamp: SFloat = Field(0.0, ge=0.0, le=1.0e9, description="Radiance clamp per sample; 0 = off.")
    roulette_start: SInt | None = Field(
        3, ge=0, le=64,
        description="Russian roulette: once a path has made this many bounces it continues with probability "
                    "min(1, sqrt(max RGB throughput)) and its throughput is divided by that probability (unbiased; "
                    "Cycles' rule, whose default corresponds to 1). null = off: every path runs to its bounce "
                    "limit. 3 keeps most of the speed at less extra noise than 1 (docs/PERFORMANCE.md).")
    hair_primary_bounds: SBool = Field(
        False, description="The hair-only visibility pass (N, Z and hair id AOVs) traces only the pixels inside the "
                           "hair's screen rectangle, found from the strand vertices (on the GPU after skinning); "
                           "false traces every pixel. The images are the same either way. Off by default: on "
                           "lavapipe the skipped rays are misses that cost next to nothing (docs/PERFORMANCE.md).")
    path_loop: Literal["auto", "megakernel", "wavefront"] = Field(
        "auto", description="How the path-tracing loop runs. megakernel: one launch per batch, each invocation runs "
                            "its paths to the end; wavefront: one launch per path vertex over the live paths, "
                            "sorted between launches by direction octant and origin cell (a CPU device runs eight "
                            "paths in lockstep, and similar rays walk the same BVH nodes). The images are the same "
                            "bit for bit. auto: the loop measured faster (docs/PERFORMANCE.md): wavefront on a CPU "
                            "device (lavapipe) and for lss_emulated on a GPU, megakernel for dots and lss on a GPU.")
    time: SFloat = Field(0.0, ge=-1.0e6, le=1.0e6, allow_inf_nan=False,
                         description="Frame time: mesh animations are evaluated here.")
    adaptive: Adaptive | None = Field(
        None, description="Adaptive sampling: pixels stop once their noise estimate is below a threshold; render.spp "
                          "is the most any pixel takes. null: every pixel takes render.spp samples. The "
                          "sample_count AOV shows what each pixel took.")
    target_error: SFloat | None = Field(
        None, gt=0.0, le=1.0, allow_inf_nan=False,
        description="A quality target instead of a sample count: render until the frame's estimated rel-MSE "
                    "against the converged image is at most this (the mean over pixels of (I - A)^2 / (I^2 + "
                    "0.01), I a pixel's mean and A the mean of its even-indexed samples, whose expectation is I's "
                    "variance), checked after every batch from adaptive.min_spp (or 16) samples on; render.spp is "
                    "the cap. metrics.json reports counts.error_estimate and target_error_reached. With "
                    "render.adaptive, pixels also stop on their own.")
    light_sampling: Literal["mis", "bsdf", "light"] = Field(
        "mis", description="How paths find the lights (sphere, rect, directional and the environment). mis: "
                           "next-event estimation and BSDF sampling, combined by the power heuristic; bsdf: BSDF "
                           "sampling only (delta lights, points and zero-angle directional lights, are then never "
                           "hit); light: next-event estimation only (area lights and the environment are not "
                           "counted when a BSDF-sampled ray hits them). All three converge to the same image; "
                           "bsdf and light are for tests.")
    denoise: SBool = Field(
        False, description="Run OIDN (through pyoidn) on the beauty after the render, guided by the albedo and N "
                           "AOVs where the job writes them; adds denoised.R, denoised.G, denoised.B to the EXR "
                           "(done by 'hairlook render'; hairpt itself ignores it).")
    reuse: SBool = Field(
        True, description="The render service may answer this job from the result of an earlier succeeded job "
                          "with the same reuse key (the job document without this field, the SHA-256 of every "
                          "file it reads, the renderer build and the device's vendor, name and driver), marked "
                          "'reused_from' that job, instead of rendering it again. false: always render (what "
                          "benchmarks and timing runs need). 'hairlook render' always renders.")

    @field_validator("adaptive")
    @classmethod
    def _min_below_cap(cls, v: Any, info: ValidationInfo) -> Any:
        spp = info.data.get("spp")
        if v is not None and spp is not None and v.min_spp > spp:
            raise ValueError(f"adaptive.min_spp = {v.min_spp} is more than render.spp = {spp}, the most samples a "
                             "pixel takes: give min_spp <= spp")
        return v

    @field_validator("aovs")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        dup = sorted({a for a in v if v.count(a) > 1})
        if dup:
            raise ValueError(f"duplicate AOV names {dup}")
        return v


class Job(_Model):
    schema_version: Annotated[Literal[1], BeforeValidator(_exactly_one)] = 1
    scene: Scene = Field(default_factory=Scene)
    geometry: Geometry = Field(default_factory=Geometry)
    lod: Lod = Field(default_factory=Lod)
    render: Render = Field(default_factory=Render)


# ---------------------------------------------------------------------------------------------------- errors
MAX_ERRORS = 50          # error lines a JobError keeps; the rest are counted in one last line
MAX_JSON_DEPTH = 64      # nesting of arrays / objects in a job document (a job needs about 8)
MAX_INT_DIGITS = 64      # digits of one JSON integer (the largest job integer, 2**32 - 1, has 10)


class JobError(Exception):
    """A job could not be read or validated. ``errors`` holds one line per problem (at most MAX_ERRORS, then one
    line '... and N more error(s)'); ``count`` is the number of problems found (``count`` may be given when the
    lines passed are already a shortened list)."""

    def __init__(self, errors: list[str], source: str | None = None, count: int | None = None):
        errors = list(errors)
        self.count = max(len(errors), count or 0)
        shown = errors[:MAX_ERRORS]
        if self.count > len(shown):
            shown.append(f"... and {self.count - len(shown)} more error(s)")
        self.errors = shown
        self.source = source
        head = f"invalid job {source}" if source else "invalid job"
        super().__init__(f"{head}: {self.count} error(s)\n" + "\n".join("  " + e for e in self.errors))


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


def _annotation_constraints(ann: Any) -> str | None:
    """Range text of the first constrained scalar inside an annotation (tuple components, union members)."""
    if typing.get_origin(ann) is Annotated:
        base, *meta = typing.get_args(ann)
        for m in meta:
            text = _constraints_text(getattr(m, "metadata", None) or [m])
            if text:
                return text
        return _annotation_constraints(base)
    for a in typing.get_args(ann):
        text = _annotation_constraints(a)
        if text:
            return text
    return None


def _field_range(loc: tuple[Any, ...]) -> str | None:
    """Full allowed range of the numeric field at ``loc`` (e.g. '[1, 16384]'), if known. Locations that end
    inside a field (a tuple component such as ``radiance.0``, a union member) take the range of that component."""
    model: Any = Job
    info = None
    for i, part in enumerate(loc):
        if isinstance(part, int):
            continue
        cands = [c for c in _unwrap(model) if isinstance(c, type) and issubclass(c, BaseModel)
                 and part in c.model_fields]   # a union of models (the lights): the first that has the field
        if not cands:
            return _annotation_constraints(info.annotation) if info is not None else None
        info = cands[0].model_fields[part]
        if i == len(loc) - 1:
            return _constraints_text(info.metadata) or _annotation_constraints(info.annotation)
        ann = info.annotation
        # step through list[...] element types
        while typing.get_origin(ann) is list or (
                typing.get_origin(ann) in (typing.Union,) and any(typing.get_origin(a) is list
                                                                   for a in typing.get_args(ann))):
            args = [a for a in _unwrap(ann) if typing.get_origin(a) is list] or [ann]
            ann = typing.get_args(args[0])[0]
        model = ann
    return _annotation_constraints(info.annotation) if info is not None else None


def _fmt_value(v: Any, limit: int = 200) -> str:
    """JSON-like text of an input value, at most ``limit`` characters, built without formatting all of a large
    or deep value (and without converting a huge integer to text)."""
    out: list[str] = []
    size = 0

    def put(text: str) -> bool:
        nonlocal size
        out.append(text)
        size += len(text)
        return size <= limit

    def rec(x: Any, depth: int) -> bool:
        if depth > 8:
            return put("...")
        if isinstance(x, bool) or x is None:
            return put(json.dumps(x))
        if isinstance(x, int):
            if x.bit_length() > 200:
                return put(f"<integer of about {int(x.bit_length() * 0.30103)} digits>")
            return put(str(x))
        if isinstance(x, float):
            return put(json.dumps(x) if math.isfinite(x) else repr(x))
        if isinstance(x, str):
            return put(json.dumps(x[:limit]) + ("..." if len(x) > limit else ""))
        if isinstance(x, dict):
            if not put("{"):
                return False
            for i, (k, val) in enumerate(x.items()):
                if (i and not put(", ")) or not put(json.dumps(str(k)[:limit]) + ": ") or not rec(val, depth + 1):
                    return False
            return put("}")
        if isinstance(x, list | tuple):
            if not put("["):
                return False
            for i, val in enumerate(x):
                if (i and not put(", ")) or not rec(val, depth + 1):
                    return False
            return put("]")
        return put(repr(x)[:limit])

    rec(v, 0)
    s = "".join(out)
    return s if len(s) <= limit else s[:limit - 3] + "..."


_TYPE_ERRORS = {"tuple_type", "float_type", "float_parsing", "int_type", "int_parsing", "list_type", "none_required",
                "string_type", "bool_type"}


def _is_union_tag(part: Any) -> bool:
    # pydantic adds the union member (e.g. 'constrained-float', 'tuple[...]') to the location; field
    # names never contain these characters.
    return isinstance(part, str) and (any(c in part for c in "[-(") or part in ("float", "int", "str", "bool"))


def _is_light_tag(loc: tuple[Any, ...], i: int) -> bool:
    # the light union's member (its type) follows the light's index: scene.lights.<i>.<type>.<field>
    return (i >= 2 and loc[i] in LIGHT_TYPES and isinstance(loc[i - 1], int) and loc[i - 2] == "lights")


def format_validation_error(err: ValidationError) -> list[str]:
    errors = err.errors(include_url=False)
    for e in errors:
        loc = tuple(e["loc"])
        # an unknown field's own name is the last part, whatever it looks like ("my-field", "int", "a[0]"):
        # only the parts above it can be union tags
        named = e["type"] == "extra_forbidden" and bool(loc)
        body = loc[:-1] if named else loc
        body = tuple(p for i, p in enumerate(body) if not _is_light_tag(body, i))
        e["loc"] = tuple(p for p in body if not _is_union_tag(p)) + (loc[-1:] if named else ())
        if e["type"] == "light_type":   # a light's 'type' names no light: the error is the type's
            e["loc"] = e["loc"] + ("type",)
            inp = e.get("input")
            e["input"] = inp.get("type") if isinstance(inp, dict) else inp
    # For unions (e.g. irradiance: float or RGB), keep the error of the member that matched the input's kind.
    # A type error is shadowed when another kind of error lies at or below its location (one pass over the
    # locations' prefixes, so a job with many errors costs linear time).
    prefixes = {tuple(o["loc"][:k]) for o in errors if o["type"] not in _TYPE_ERRORS for k in range(len(o["loc"]) + 1)}
    errors = [e for e in errors if e["type"] not in _TYPE_ERRORS or tuple(e["loc"]) not in prefixes]
    lines = []
    for e in errors:
        loc = tuple(e["loc"])
        path = ".".join(str(p) for p in loc) or "<job>"
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e["type"] == "extra_forbidden" and loc:
            msg = f"unknown field '{loc[-1]}' (extra inputs are not permitted)"
        elif e["type"] in ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "int_type",
                           "float_type", "int_parsing", "float_parsing", "int_from_float"):
            rng = _field_range(loc)
            if rng:
                msg += f"; allowed range {rng}"
        lines.append(f"{path}: {msg} (got {_fmt_value(e.get('input'))})")
    return lines


def _unencodable(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def _structure_error(data: Any) -> str | None:
    """A JobError line when ``data`` nests arrays / objects deeper than MAX_JSON_DEPTH, or holds a string (a value
    or a key) with an unpaired UTF-16 surrogate (``"\\ud800"``: valid JSON syntax, but no Unicode text, so
    nothing can store or print it); checked without recursion. Else None."""
    stack = [(data, 1, "")]
    while stack:
        node, depth, where = stack.pop()
        if isinstance(node, str):
            if _unencodable(node):
                return (f"<json>: {where or 'the document'}: a string with an unpaired UTF-16 surrogate "
                        "(\\ud800-\\udfff not in a pair); JSON text must be Unicode")
        elif isinstance(node, dict | list | tuple):
            if depth > MAX_JSON_DEPTH:
                return (f"<json>: arrays / objects nested more than {MAX_JSON_DEPTH} levels deep (a job needs about "
                        "8)")
            if isinstance(node, dict):
                for k, v in node.items():
                    if _unencodable(k):
                        return (f"<json>: {where or 'the document'}: a key with an unpaired UTF-16 surrogate; JSON "
                                "text must be Unicode")
                    stack.append((v, depth + 1, f"{where}.{k}" if where else k))
            else:
                stack.extend((c, depth + 1, f"{where}.{i}" if where else str(i)) for i, c in enumerate(node))
    return None


def validate_job(data: Any, source: str | None = None) -> Job:
    """Validate a job document (parsed JSON); raises JobError naming each bad field, its value and what is
    allowed."""
    problem = _structure_error(data)
    if problem:
        raise JobError([problem], source)
    try:
        return Job.model_validate(data)
    except ValidationError as err:
        raise JobError(format_validation_error(err), source) from None
    except RecursionError:
        raise JobError(["<json>: the document is nested too deeply to validate"], source) from None


class _Refused(Exception):
    def __init__(self, line: str):
        super().__init__(line)
        self.line = line


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            others = ", ".join(json.dumps(x) for x in list(out)[:8])
            raise _Refused(f"<json>: duplicate key {json.dumps(k)[:100]} in an object (keys so far: {others}); "
                           "every key may appear once")
        out[k] = v
    return out


def _int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise _Refused(f"<json>: an integer of {digits} digits (at most {MAX_INT_DIGITS}; no job field takes a "
                       "number that large)")
    return int(text)


def _constant(name: str) -> Any:
    raise _Refused(f"<json>: {name} is not JSON (numbers must be finite)")


def parse_job_json(data: bytes | str, source: str | None = None, max_bytes: int | None = None) -> Any:
    """Parse the text of a job document strictly (UTF-8; at most ``max_bytes``, default the budget's
    max_job_bytes; no NaN / Infinity; no duplicate keys; integers of at most MAX_INT_DIGITS digits; nesting at most
    MAX_JSON_DEPTH). Returns the parsed value; raises JobError with one line naming the problem."""
    limit = Budget().max_job_bytes if max_bytes is None else max_bytes
    if len(data) > limit:
        raise JobError([f"<file>: the job is {len(data)} bytes, more than the limit of {limit} (max_job_bytes)"],
                       source)
    if isinstance(data, bytes | bytearray | memoryview):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            bad = bytes(data)[e.start:e.start + 1]
            raise JobError([f"<file>: not UTF-8 text: byte 0x{bad.hex()} at offset {e.start} cannot be decoded "
                            f"({e.reason}); a job file is UTF-8 JSON"], source) from None
    else:
        text = data
    if text.startswith("\ufeff"):
        text = text[1:]   # a UTF-8 byte order mark is not part of the document
    try:
        value = json.loads(text, object_pairs_hook=_pairs, parse_int=_int, parse_constant=_constant)
    except _Refused as e:
        raise JobError([e.line], source) from None
    except json.JSONDecodeError as e:
        raise JobError([f"<json>: {e.msg} at line {e.lineno} column {e.colno}"], source) from None
    except RecursionError:
        raise JobError([f"<json>: arrays / objects nested too deeply to parse (at most {MAX_JSON_DEPTH} levels)"],
                       source) from None
    except ValueError as e:   # e.g. the int-string conversion limit, should a number slip past the hooks
        raise JobError([f"<json>: {' '.join(str(e).split())[:200]}"], source) from None
    problem = _structure_error(value)
    if problem:
        raise JobError([problem], source)
    return value


def read_job_json(path: str | Path, max_bytes: int | None = None) -> Any:
    """Read a job file (a regular file of at most ``max_bytes``, default the budget's max_job_bytes, checked
    before it is read) and parse it with parse_job_json. Raises JobError naming the file."""
    p = Path(path)
    limit = Budget().max_job_bytes if max_bytes is None else max_bytes
    try:
        data = read_limited(os.fspath(p), limit, limit_name="max_job_bytes, HAIRLOOK_MAX_JOB_BYTES")
    except InputRefused as e:
        raise JobError([f"<file>: cannot read job file: {e}"], str(p)) from None
    return parse_job_json(data, str(p), max_bytes=limit)


def load_job(path: str | Path, max_bytes: int | None = None) -> Job:
    """Read and validate a job file; raises JobError naming each bad field, its value and the allowed range."""
    return validate_job(read_job_json(path, max_bytes), str(Path(path)))


def job_json_schema() -> dict[str, Any]:
    schema = Job.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "hairlook job"
    return schema


def job_json_schema_text() -> str:
    return json.dumps(job_json_schema(), indent=2, sort_keys=True) + "\n"


# ?target_error= on POST /v1/jobs: a quality target instead of a sample count.
TARGET_ERROR_SPP_CAP = 1024


def with_target_error(document: Any, target: float) -> Any:
    """The job document asking for ``target`` (render.target_error), with render.spp, the cap, raised to
    TARGET_ERROR_SPP_CAP unless the document gives spp itself. A document that is not an object is returned as it
    is (validation names what is wrong with it)."""
    if not isinstance(document, dict):
        return document
    doc = copy.deepcopy(document)
    render = doc.get("render")
    if render is None:
        render = doc["render"] = {}
    if not isinstance(render, dict):
        return doc
    render["target_error"] = target
    render.setdefault("spp", TARGET_ERROR_SPP_CAP)
    return doc

