"""The prepared scene (``scene.json``): what ``hairlook prepare`` writes and ``hairpt render`` reads.

This is the one declaration of that file; ``api/scene.schema.json`` is generated from it. Positions are in render
space (world minus ``origin``: the groom or mesh placement nearest the camera, hairlook.prepare.pipeline.render_origin), arrays live in raw little-endian files next to scene.json
(``*_file`` fields, relative to it). hairpt rejects a ``format`` or ``version`` it does not know and a missing
field (docs/RENDERER.md); a change of meaning or layout bumps ``SCENE_VERSION``.

Version 3 (lookdev lighting): every light record carries ``type`` ("directional", "sphere" or "rect") and the
fields of all three (``direction``, ``cos_angle``, ``irradiance``, ``radiance``, ``position``, ``radius``,
``axis_u``, ``axis_v``, ``two_sided``; the ones a type does not use are zero), in radiometric units converted from
the job's Blender Cycles units by prepare (hairlook.prepare.pipeline.light_record); ``render.light_sampling`` is
new. A version-2 hairpt would read every light as a directional one.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hairlook.schema.job import Job

SCENE_FORMAT = "hairlook-prepared"
SCENE_VERSION = 3

Vec3 = tuple[float, float, float]
Bounds = tuple[Vec3, Vec3]
Count = Annotated[int, Field(ge=0)]


class _Record(BaseModel):
    # A non-finite number is an error where it arises (prepare), never an Infinity or null in the file.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SceneMaterial(_Record):
    """A groom's hair material, converted for the GPU's HairMaterialGpu (hairlook.prepare.materials)."""
    model: Literal["far_field", "chiang"]
    sigma_a: Vec3                    # strand-independent absorption (melanin / absorption / color, plus tint)
    beta_m: float                    # longitudinal roughness
    beta_n: float                    # azimuthal roughness
    alpha_rad: float                 # cuticle tilt
    eta: float                       # index of refraction
    lobe_mult: Vec3                  # R, TT, TRT multipliers
    vary_melanin: bool               # the shader recomputes sigma_a per hit from ``melanin``
    melanin: Vec3                    # root, tip, redness
    tint_sigma_a: Vec3
    melanin_randomize: float
    roughness_randomize: float
    coat: float


class GroomLodRecord(_Record):
    """What LOD did to a groom (reported, not read by the renderer)."""
    strand_fraction_applied: float
    strands_kept: Count
    strands_requested: Count
    radius_scale: float
    on_screen: bool
    projected_area: float
    budget_share: float | None
    budget_limited: bool
    vertex_skip: bool
    degenerate_mode: str
    strands_culled_hidden: Count
    camera_distance: float


class SceneGroom(_Record):
    name: str
    source: str
    strands_in: Count
    strands: Count                   # live strands (after LOD)
    strands_emitted: Count           # strands in the arrays (live + zero-radius ones)
    segments_in: Count
    segments: Count
    segments_emitted: Count
    vertices: Count
    vertices_file: str               # float32 x, y, z, radius per vertex
    tangents_file: str               # float32 x, y, z, 0 per vertex
    segments_file: str               # uint32 per segment unit (see segment_order / segments_per_box)
    bounds: Bounds
    max_radius: float
    segment_order: str
    segments_per_box: int
    boxes_per_segment: int
    box_table_file: str | None       # split boxes in their own order (None: consecutive)
    segment_order_impl: str | None   # "native" or "numpy" for SAH, None for the other orders
    material: SceneMaterial
    lod: GroomLodRecord
    skin_mesh: int | None = None             # skinned to this mesh (the skin fields come together)
    skin_file: str | None = None
    strand_offsets_file: str | None = None
    deformed_reference_file: str | None = None
    deformed_bounds: Bounds | None = None


class SceneMesh(_Record):
    name: str
    vertices: Count
    triangles: Count
    positions_file: str              # float32 x, y, z, 1 per vertex (deformed pose)
    normals_file: str                # float32 x, y, z, 0 per vertex
    indices_file: str                # uint32 3 per triangle
    rest_positions_file: str         # float32 x, y, z, 1 per vertex (rest pose, skin binding)
    albedo: Vec3
    bounds: Bounds
    animated: bool
    time: float


class SceneCamera(_Record):
    position: Vec3                   # always 0 in render space
    forward: Vec3
    right: Vec3                      # scaled by the half sensor width over the focal length
    up: Vec3                         # scaled likewise times the aspect ratio


class SceneLight(_Record):
    """One light in render space (version 3). Units: W/m^2, W/sr, W m^-2 sr^-1; fields a type does not use are 0
    (``direction`` [0, 0, 1] for a sphere)."""
    type: Literal["directional", "sphere", "rect"]
    direction: Vec3                  # directional: unit vector towards the light; rect: unit normal of its emitting
                                     # face; sphere: [0, 0, 1]
    cos_angle: float                 # directional: cosine of the angular radius (1 = delta); others 1.0
    irradiance: Vec3                 # directional: irradiance at normal incidence (W/m^2); sphere of radius 0:
                                     # intensity (W/sr); others [0, 0, 0]
    radiance: Vec3                   # sphere (radius > 0) and rect: emitted radiance (W m^-2 sr^-1), per face
                                     # for a two-sided rect; else [0, 0, 0]
    position: Vec3                   # sphere and rect: centre (render space); directional [0, 0, 0]
    radius: float                    # sphere; else 0
    axis_u: Vec3                     # rect: half the width along the width direction; else [0, 0, 0]
    axis_v: Vec3                     # rect: half the height along the height direction, cross(axis_u, axis_v)
                                     # along ``direction``; else [0, 0, 0]
    two_sided: bool                  # rect: both faces emit ``radiance``; else false


class SceneEnvironment(_Record):
    type: Literal["uniform", "latlong"]
    radiance: Vec3
    file: str | None                 # absolute path of the latlong map
    rotation_rad: float


class SceneAdaptive(_Record):
    noise_threshold: float
    min_spp: int


class SceneRender(_Record):
    width: int
    height: int
    spp: int
    spp_per_batch: int
    max_bounces: int
    max_opaque_bounces: int
    seed: int
    aovs: list[str]
    clamp: float | None
    roulette_start: int              # -1: no Russian roulette
    hair_primary_bounds: bool
    path_loop: Literal["auto", "megakernel", "wavefront"]
    # mis: next-event estimation + BSDF sampling, power heuristic; bsdf / light: one strategy only. Version 3.
    light_sampling: Literal["mis", "bsdf", "light"]
    # render.adaptive: {"noise_threshold": t >= 0, "min_spp": n >= 1}, or null: every pixel takes spp samples.
    # prepare always writes it; hairpt reads it as optional (a hairpt that ignores it renders the uniform image,
    # which is still right, so it needs no new version).
    adaptive: SceneAdaptive | None
    # render.target_error: the frame's estimated rel-MSE to stop at, or null. Optional for hairpt likewise.
    target_error: float | None


class SceneGeometry(_Record):
    mode: Literal["auto", "dots", "lss", "lss_emulated", "off"]
    smooth_tangents: bool
    # lss and lss_emulated shape (job geometry.end_caps): "chained" = every vertex's sphere (the native
    # VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_CHAINED_NV), "none" = open cones (END_CAPS_MODE_NONE_NV).
    # Added in version 2.
    end_caps: Literal["chained", "none"]


class PreparedScene(_Record):
    format: Literal["hairlook-prepared"] = SCENE_FORMAT
    version: Literal[3] = SCENE_VERSION
    job: Job                         # the validated job it came from (with every default filled in)
    job_path: str
    grooms: list[SceneGroom]
    meshes: list[SceneMesh]
    origin: Vec3                     # world position of render space's origin
    camera: SceneCamera
    lights: list[SceneLight]
    environment: SceneEnvironment
    render: SceneRender
    geometry: SceneGeometry
    # Content hash (hex) of everything hairpt uploads or builds as geometry: every groom's and mesh's array files
    # as written and their records' geometry fields (counts, bounds, max_radius, box grouping, skin_mesh,
    # segment order), the meshes' time, geometry.mode and geometry.end_caps; nothing of materials, mesh albedo,
    # names, lights, environment or the render block (hairlook.prepare.pipeline.geometry_key). hairpt may keep
    # device buffers and BLAS across scenes of equal keys. Optional for hairpt (null or absent: no reuse).
    geometry_key: str | None = None


SKIN_FIELDS = ("skin_mesh", "skin_file", "strand_offsets_file", "deformed_reference_file", "deformed_bounds")


def scene_json_text(scene: PreparedScene) -> str:
    """scene.json's text: every field written, except the skin fields of a groom that is not skinned."""
    data = scene.model_dump(mode="json")
    for g in data["grooms"]:
        for k in SKIN_FIELDS:
            if g[k] is None:
                del g[k]
    return json.dumps(data, indent=1) + "\n"


def scene_json_schema() -> dict[str, Any]:
    schema = PreparedScene.model_json_schema(mode="serialization")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "hairlook prepared scene (scene.json)"
    return schema


def scene_json_schema_text() -> str:
    return json.dumps(scene_json_schema(), indent=2, sort_keys=True) + "\n"
