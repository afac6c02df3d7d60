"""Turntables: N frames of one job with the camera, one light, the environment map or the lookdev rig orbiting
the groom.

A spec is ``{"frames": N, "orbit": "camera" | "light" | "environment" | "rig", "degrees": 360, "axis": "up",
"light": 0, "fps": 24}``:

* frame k (0 <= k < N) is the base job turned by ``k * degrees / N`` degrees (right-handed about the axis), so a
  full turn does not repeat its first frame and loops seamlessly; frame 0 is the base job itself;
* ``axis`` is ``"up"`` (the default: the camera's ``up`` vector, the vertical of the shot) or ``"x"`` / ``"y"`` /
  ``"z"`` (a world axis);
* ``orbit: camera`` turns the camera rigidly about the axis through its ``look_at`` point: the position turns,
  the target stays, the up vector turns with it (it is the axis itself for ``"up"``), so the distance to the
  target and the height along the axis are kept;
* ``orbit: light`` turns ``scene.lights[light]``: a directional light's ``direction_to_light`` about the axis (it
  has no position); a sphere or rect light rigidly about the axis through ``camera.look_at`` (its position, and a
  rect's ``direction`` or ``look_at`` and ``up``). A light made by ``scene.rig`` is refused (orbit ``rig``);
* ``orbit: environment`` adds the angle to ``scene.environment.rotation_deg`` (the map turns about +z, so the axis
  is ``"up"`` or ``"z"``), wrapped into [-360, 360]; the job's environment must be a ``latlong`` map;
* ``orbit: rig`` adds the angle to ``scene.rig.rotation_deg`` (the rig turns about ``camera.up`` around
  ``camera.look_at``, so the axis is ``"up"``), wrapped likewise; validation moves the rig's lights.

The camera stays in every orbit but ``camera``. ``SPEC_SCHEMA`` is the spec as JSON Schema (the API's request
body and the artist page), ``parse_spec`` checks a spec (TurntableError naming the field, the value and what is
allowed), ``check_job`` checks it against a validated job (the light index, the environment, the rig),
``frame_job`` builds frame k's job document, ``frame_label`` names a frame. Pure: no I/O.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

from hairlook.schema.job import Camera, DirectionalLight, Job, RectLight, SphereLight

MIN_FRAMES = 2
MAX_FRAMES = 360
MAX_DEGREES = 3600.0
MAX_FPS = 50
AXES = AXES_ALL = ("up", "x", "y", "z")
ORBITS = ("camera", "light", "environment", "rig")
# the axes each orbit can turn about (environment maps turn about +z, the rig about camera.up)
ORBIT_AXES = {"camera": AXES_ALL, "light": AXES_ALL, "environment": ("up", "z"), "rig": ("up",)}
WORLD_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
FIELDS = ("frames", "orbit", "degrees", "axis", "light", "fps")
DIGITS = 12          # decimals kept in the rotated vectors (no 1e-16 noise in the frame documents)

Vec = tuple[float, float, float]


# The spec as JSON Schema: the turntable of a POST /v1/batches body (the OpenAPI document) and of the artist page.
SPEC_SCHEMA: dict[str, Any] = {
    "type": "object", "required": ["frames"], "additionalProperties": False,
    "properties": {
        "frames": {"type": "integer", "minimum": MIN_FRAMES, "maximum": MAX_FRAMES,
                   "description": "number of frames (also at most max_wedge_combinations); frame k is turned by "
                                  "k * degrees / frames"},
        "orbit": {"type": "string", "enum": list(ORBITS), "default": "camera",
                  "description": "camera: the camera orbits its look_at point; light: scene.lights[light] "
                                 "turns; environment: scene.environment.rotation_deg (a latlong map); rig: "
                                 "scene.rig.rotation_deg"},
        "degrees": {"type": "number", "default": 360, "minimum": -int(MAX_DEGREES), "maximum": int(MAX_DEGREES),
                    "description": "the whole turn (non-zero; negative turns clockwise about the axis)"},
        "axis": {"type": "string", "enum": list(AXES), "default": "up",
                 "description": "up: the camera's up vector; x, y, z: a world axis"},
        "light": {"type": ["integer", "null"], "minimum": 0,
                  "description": "the light to turn (orbit light only; null or absent: light 0)"},
        "fps": {"type": "integer", "minimum": 1, "maximum": MAX_FPS, "default": 24,
                "description": "frames per second of the animation"},
    },
}


class TurntableError(ValueError):
    """A turntable spec is unusable; the message names the field, the value and what is allowed."""


@dataclass(frozen=True)
class TurntableSpec:
    frames: int
    orbit: str = "camera"
    degrees: float = 360.0
    axis: str = "up"
    light: int | None = None     # the light index (orbit 'light' only; 0 unless given)
    fps: int = 24

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def angle(self, k: int) -> float:
        return frame_angle(k, self.frames, self.degrees)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)) and math.isfinite(v)


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def parse_spec(raw: Any, max_frames: int | None = None, where: str = "turntable") -> TurntableSpec:
    """The spec from its JSON object; ``max_frames`` lowers the frame limit (the service passes
    max_wedge_combinations)."""
    if not isinstance(raw, dict):
        raise TurntableError(f"{where}: an object {{\"frames\": N, \"orbit\": \"camera\" | \"light\", ...}} is "
                             f"required, got {_show(raw)}")
    unknown = sorted(str(k) for k in raw if k not in FIELDS)
    if unknown:
        raise TurntableError(f"{where}: unknown field(s) {', '.join(unknown)}; allowed: {', '.join(FIELDS)}")
    if max_frames is not None and max_frames < MIN_FRAMES:
        raise TurntableError(f"{where}.frames: got {_show(raw.get('frames'))}; a turntable needs at least "
                             f"{MIN_FRAMES} frames but max_wedge_combinations (HAIRLOOK_MAX_WEDGE_COMBINATIONS) "
                             f"is {max_frames}")
    limit = MAX_FRAMES if max_frames is None else min(MAX_FRAMES, max_frames)
    if "frames" not in raw:
        raise TurntableError(f"{where}.frames: required (an integer {MIN_FRAMES}..{limit})")
    frames = raw["frames"]
    if not _is_int(frames) or not MIN_FRAMES <= frames <= limit:
        why = (f" (at most {max_frames}: max_wedge_combinations, HAIRLOOK_MAX_WEDGE_COMBINATIONS)"
               if max_frames is not None and max_frames < MAX_FRAMES else "")
        raise TurntableError(f"{where}.frames: got {_show(frames)}; allowed: an integer {MIN_FRAMES}..{limit}{why}")
    orbit = raw.get("orbit", "camera")
    if orbit not in ORBITS:
        raise TurntableError(f"{where}.orbit: got {_show(orbit)}; allowed: {' | '.join(ORBITS)}")
    degrees = raw.get("degrees", 360.0)
    if not _is_number(degrees) or degrees == 0 or abs(degrees) > MAX_DEGREES:
        raise TurntableError(f"{where}.degrees: got {_show(degrees)}; allowed: a non-zero number in "
                             f"[-{MAX_DEGREES:g}, {MAX_DEGREES:g}] (negative turns clockwise)")
    axis = raw.get("axis", "up")
    if axis not in AXES:
        raise TurntableError(f"{where}.axis: got {_show(axis)}; allowed: {' | '.join(AXES)} "
                             "(up: the camera's up vector)")
    if axis not in ORBIT_AXES[orbit]:
        raise TurntableError(f"{where}.axis: got {_show(axis)}; allowed with orbit {orbit!r}: "
                             f"{' | '.join(ORBIT_AXES[orbit])} ("
                             + ("the map turns about +z, environment.rotation_deg)" if orbit == "environment"
                                else "the rig turns about camera.up, rig.rotation_deg)"))
    light = raw.get("light")
    if orbit != "light" and light is not None:
        raise TurntableError(f"{where}.light: got {_show(light)}; allowed only with orbit 'light' "
                             f"(orbit is {orbit!r})")
    if orbit == "light":
        light = 0 if light is None else light
        if not _is_int(light) or light < 0:
            raise TurntableError(f"{where}.light: got {_show(light)}; allowed: a light index, an integer >= 0")
    fps = raw.get("fps", 24)
    if not _is_int(fps) or not 1 <= fps <= MAX_FPS:
        raise TurntableError(f"{where}.fps: got {_show(fps)}; allowed: an integer 1..{MAX_FPS}")
    return TurntableSpec(frames=frames, orbit=orbit, degrees=float(degrees), axis=axis, light=light, fps=fps)


def check_job(spec: TurntableSpec, job: Job, where: str = "turntable") -> None:
    """The parts of ``spec`` that depend on the (validated) job: the light index (not a rig's light), a lat-long
    environment for orbit 'environment', a rig for orbit 'rig'."""
    if spec.orbit == "light":
        n = len(job.scene.lights)
        if n == 0:
            raise TurntableError(f"{where}.light: got {spec.light}; the job has no lights (scene.lights is "
                                 "empty), so orbit 'light' has nothing to turn")
        if spec.light is None or spec.light >= n:
            raise TurntableError(f"{where}.light: got {spec.light}; allowed: 0..{n - 1} (the job has {n} "
                                 "light(s) in scene.lights)")
        role = job.scene.lights[spec.light].rig
        if role is not None:
            own = sum(1 for light in job.scene.lights if light.rig is None)
            allowed = f"0..{own - 1}" if own else "none"
            raise TurntableError(f"{where}.light: got {spec.light}; that is the rig's {role} light (made from "
                                 f"scene.rig): use orbit 'rig' to turn the rig; lights of the job's own: {allowed}")
    elif spec.orbit == "environment" and job.scene.environment.type != "latlong":
        raise TurntableError(f"{where}.orbit: got 'environment'; the job's scene.environment.type is "
                             f"{job.scene.environment.type!r}, which looks the same at every rotation: orbit "
                             "'environment' needs a 'latlong' map")
    elif spec.orbit == "rig" and job.scene.rig is None:
        raise TurntableError(f"{where}.orbit: got 'rig'; the job has no scene.rig to turn (give scene.rig, e.g. "
                             "{\"preset\": \"studio\"})")


# ------------------------------------------------------------------------------------------------ the math
def frame_angle(k: int, frames: int, degrees: float) -> float:
    """Frame k's angle in degrees: k * degrees / frames."""
    return k * degrees / frames


def _unit(v: Vec) -> Vec:
    n = math.sqrt(sum(c * c for c in v))
    if n < 1e-12:
        raise TurntableError(f"axis: {list(v)} is not a direction (zero length)")
    return (v[0] / n, v[1] / n, v[2] / n)


def rotate(v: Vec, axis: Vec, degrees: float) -> Vec:
    """``v`` turned by ``degrees`` about the unit-length direction ``axis`` (Rodrigues, right-handed)."""
    k = _unit(axis)
    t = math.radians(degrees)
    c, s = math.cos(t), math.sin(t)
    dot = k[0] * v[0] + k[1] * v[1] + k[2] * v[2]
    cross = (k[1] * v[2] - k[2] * v[1], k[2] * v[0] - k[0] * v[2], k[0] * v[1] - k[1] * v[0])
    return tuple(v[i] * c + cross[i] * s + k[i] * dot * (1.0 - c) for i in range(3))  # type: ignore[return-value]


def orbit_point(p: Vec, pivot: Vec, axis: Vec, degrees: float) -> Vec:
    """``p`` turned about the line through ``pivot`` along ``axis``."""
    r = rotate((p[0] - pivot[0], p[1] - pivot[1], p[2] - pivot[2]), axis, degrees)
    return (pivot[0] + r[0], pivot[1] + r[1], pivot[2] + r[2])


def axis_vector(axis: str, camera_up: Vec) -> Vec:
    """The unit axis direction: a world axis, or the camera's up vector for 'up'."""
    return _unit(camera_up if axis == "up" else WORLD_AXES[axis])


def _clean(v: Vec) -> list[float]:
    return [round(float(c), DIGITS) + 0.0 for c in v]


def _vec(value: Any, default: Vec) -> Vec:
    if isinstance(value, list | tuple) and len(value) == 3:
        return (float(value[0]), float(value[1]), float(value[2]))
    return default


def _camera_defaults() -> dict[str, Vec]:
    fields = Camera.model_fields
    return {name: tuple(fields[name].default) for name in ("position", "look_at", "up")}   # type: ignore[misc]


def frame_job(base: dict[str, Any], spec: TurntableSpec, k: int) -> dict[str, Any]:
    """Frame k's job document: a copy of ``base`` (a valid job document) with the camera, the light, the
    environment map or the rig turned by ``spec.angle(k)``. Frame 0, and any whole number of turns, is ``base``
    unchanged. A camera or light list the base leaves to its defaults is written out (with the schema's defaults)
    before it is turned. ``spec.light`` counts the job's own lights (those without 'rig'), as check_job does."""
    if not 0 <= k < spec.frames:
        raise TurntableError(f"frame {k}: allowed 0..{spec.frames - 1}")
    data = copy.deepcopy(base)
    angle = spec.angle(k)
    if math.remainder(angle, 360.0) == 0.0:
        return data
    scene = data.setdefault("scene", {})
    defaults = _camera_defaults()
    camera = scene.get("camera")
    if not isinstance(camera, dict):
        camera = scene["camera"] = {}
    up = _vec(camera.get("up"), defaults["up"])
    axis = axis_vector(spec.axis, up)
    if spec.orbit == "camera":
        target = _vec(camera.get("look_at"), defaults["look_at"])
        position = _vec(camera.get("position"), defaults["position"])
        camera["position"] = _clean(orbit_point(position, target, axis, angle))
        if "look_at" not in camera:
            camera["look_at"] = list(target)
        camera["up"] = list(up) if spec.axis == "up" else _clean(rotate(up, axis, angle))
        return data
    if spec.orbit in ("environment", "rig"):
        block = scene.get(spec.orbit)
        if not isinstance(block, dict):
            block = scene[spec.orbit] = {}
        base_deg = block.get("rotation_deg", 0.0)
        if not _is_number(base_deg):
            raise TurntableError(f"scene.{spec.orbit}.rotation_deg: got {_show(base_deg)}; a number is required")
        block["rotation_deg"] = wrap_degrees(base_deg + angle)
        return data
    lights = scene.get("lights")
    if lights is None:
        lights = scene["lights"] = [DirectionalLight().model_dump(mode="json")]
    # the job's own lights come first in the validated list (the rig's follow): index among those of the document
    own = [light for light in lights if not (isinstance(light, dict) and light.get("rig") is not None)]
    light = own[spec.light or 0]
    kind = light.get("type", "directional")
    if kind == "directional":
        default_dir = tuple(DirectionalLight.model_fields["direction_to_light"].default)
        direction = _vec(light.get("direction_to_light"), default_dir)   # type: ignore[arg-type]
        light["direction_to_light"] = _clean(rotate(direction, axis, angle))
        return data
    pivot = _vec(camera.get("look_at"), defaults["look_at"])
    position = _vec(light.get("position"), _light_default(kind, "position"))
    light["position"] = _clean(orbit_point(position, pivot, axis, angle))
    if kind == "rect":
        if light.get("direction") is not None:
            light["direction"] = _clean(rotate(_vec(light["direction"], (0.0, 0.0, 1.0)), axis, angle))
        elif light.get("look_at") is not None:   # (absent: camera.look_at, on the axis)
            light["look_at"] = _clean(orbit_point(_vec(light["look_at"], pivot), pivot, axis, angle))
        light["up"] = _clean(rotate(_vec(light.get("up"), _light_default(kind, "up")), axis, angle))
    return data


def wrap_degrees(deg: float) -> float:
    """``deg`` brought into [-360, 360] by whole turns (the range of the rotation_deg fields), sign kept."""
    out = math.fmod(deg, 360.0) if abs(deg) > 360.0 else deg
    return round(out, DIGITS) + 0.0


def _light_default(kind: str, name: str) -> Vec:
    model = RectLight if kind == "rect" else SphereLight
    return tuple(model.model_fields[name].default)   # type: ignore[return-value]


def iter_frames(base: dict[str, Any], spec: TurntableSpec) -> Iterator[tuple[int, float, dict[str, Any]]]:
    """(k, angle in degrees, job document) for every frame, built one at a time."""
    for k in range(spec.frames):
        yield k, spec.angle(k), frame_job(base, spec, k)


def frame_label(k: int, angle: float, sep: str = " ") -> str:
    """The frame's label, 'frame 003 90 deg' (``sep`` between the frame and its angle)."""
    return f"frame {k:03d}{sep}{angle:g} deg"
