// hairlook: every GPU-visible struct and binding number, shared by C++ (renderer_cpp) and GLSL (shaders).
// C++ includes this with __cplusplus defined and static_asserts the sizes; GLSL includes it directly.
// All structs are made of 16-byte vec4/uvec4 members (or 4-byte scalars packed to 16), so std140, std430,
// scalar layout and C++ agree without padding rules.
#ifndef HAIRLOOK_HOST_DEVICE_H
#define HAIRLOOK_HOST_DEVICE_H

#ifdef __cplusplus
#include <cstdint>
namespace hl {
using uint = uint32_t;
struct vec4 { float x, y, z, w; };
struct uvec4 { uint32_t x, y, z, w; };
#define HL_CONST static constexpr uint32_t
#else
#define HL_CONST const uint
#endif

// ---- descriptor set 0, ray-tracing pipeline -------------------------------------------------------------
#define B_TLAS            0   // accelerationStructureEXT
#define B_FRAME           1   // uniform FrameParams
#define B_ACCUM           2   // vec4 per pixel of the tile: sum of beauty rgb, sum of alpha (coverage)
#define B_AOV_ACCUM       3   // AovAccum per pixel of the tile (first-hit albedo, specular albedo, roughness; sums)
#define B_VIS             4   // Visibility per pixel of the tile, written by opaque_primary and hair_primary
// (B_ACCUM, B_AOV_ACCUM and B_VIS hold one tile of rows, PushConstants.batch.w its first row; a frame that fits
//  the device's limits is one tile. Index of a pixel: gl_LaunchIDEXT.y * width + gl_LaunchIDEXT.x.)
#define B_HAIR_VERTS      5   // vec4 per strand vertex: model-space position xyz, radius w (global buffer)
#define B_HAIR_TANGENTS   6   // vec4 per strand vertex: unit tangent xyz, w = parameter along strand [0,1]
#define B_HAIR_SEGMENTS   7   // SegmentRef per segment in BVH (primitive) order, all grooms concatenated
#define B_GROOMS          8   // GroomGpu per groom (instance custom index = groom index)
#define B_HAIR_MATERIALS  9   // HairMaterialGpu per groom material
#define B_MESH_VERTS     10   // vec4 per mesh vertex: position xyz
#define B_MESH_NORMALS   11   // vec4 per mesh vertex: normal xyz
#define B_MESH_INDICES   12   // uint, three per triangle (global buffer)
#define B_MESHES         13   // MeshGpu per mesh (instance custom index = HL_MESH_INDEX_BASE + mesh index)
#define B_LIGHTS         14   // LightGpu per light
#define B_ENVMAP         15   // vec4 per texel of the lat-long environment: rgb radiance; w: the importance-sampling
                              // distribution's conditional CDF of the texel's row at the texel's right edge
                              // (EnvDistribution in renderer_cpp/src/envmap.h builds it; 1 at the row's last texel)
#define B_HAIR_RECT      16   // uvec4: the hair's screen rectangle (hair_rect.comp): min x, min y, ~max x, ~max y
#define B_COUNTERS       17   // RenderCounters: what the passes count (atomically)
// The wavefront path loop (render.path_loop "wavefront", pathtrace_wave.rgen and the wave_*.comp kernels): one
// PathState per path of the wave, slot = sample of the chunk * pixels of the tile + pixel of the tile.
#define B_WAVE_PATHS     18   // PathState per slot
#define B_WAVE_KEYS      19   // uint per slot: the sort key of the slot's next ray (WAVE_KEY_DEAD once it has ended)
#define B_WAVE_ORDER     20   // uint per slot: the live slots sorted by key (what the next wave's launch index reads)
#define B_WAVE_HIST      21   // uint per key (WAVE_KEYS), then the number of live paths: counts, then offsets
#define B_ENV_MARGINAL   22   // float per row of the lat-long map: the marginal CDF over rows at the row's lower edge
                              // (1 at the last row); one float 0 when the environment is not importance-sampled
#define B_ADAPTIVE       23   // AdaptivePixel per pixel of the tile (render.adaptive; one record when off)
#define B_COUNT          24   // number of bindings in the ray-tracing set

// ---- descriptor set 0, probe compute pipelines (issue tests run the shipped shader code through these) ----
#define B_PROBE_IN        0   // ProbeRay[]
#define B_PROBE_OUT       1   // ProbeHit[]

// ---- descriptor set 0, BSDF probe compute pipeline (bsdf_probe.comp) -----------------------------------
#define HL_HAS_BSDF_PROBE
#define B_BSDF_PROBE_IN       0   // BsdfProbeIn[]
#define B_BSDF_PROBE_MATERIAL 1   // HairMaterialGpu[] (usually one; BsdfProbeIn.mode.y picks the record)
#define B_BSDF_PROBE_OUT      2   // BsdfProbeOut[]

// ---- descriptor set 0, environment probe (env_probe.comp: envmap.glsl's sampling on a map hairpt loaded) ------
#define HL_HAS_ENV_PROBE
#define B_ENV_PROBE_IN        0   // EnvProbeIn[]
#define B_ENV_PROBE_TEXELS    1   // the map's texels with their conditional CDFs (as B_ENVMAP)
#define B_ENV_PROBE_MARGINAL  2   // its marginal CDF (as B_ENV_MARGINAL)
#define B_ENV_PROBE_OUT       3   // EnvProbeOut[]

// ---- descriptor set 0, hair compute passes (skin_hair.comp, hair_geometry.comp) ---------------------------
#define B_CS_HAIR_VERTS     0   // vec4[] hair vertices of all grooms (skinning writes, geometry reads)
#define B_CS_HAIR_TANGENTS  1   // vec4[] hair tangents (skinning rotates them)
#define B_CS_REST_VERTS     2   // vec4[] rest-pose vertices of the groom being skinned (local)
#define B_CS_REST_TANGENTS  3   // vec4[] rest-pose tangents of that groom (local)
#define B_CS_STRANDS        4   // uint[] first vertex (local) of each strand, strand_count + 1 entries
#define B_CS_SKIN           5   // uvec4[] HairRootSkin per strand
#define B_CS_MESH_REST      6   // vec4[] rest positions of the skin mesh
#define B_CS_MESH_DEFORMED  7   // vec4[] deformed positions of the skin mesh
#define B_CS_MESH_INDICES   8   // uint[] triangle indices of the skin mesh
#define B_CS_SEGMENTS       9   // SegmentRef[] (global)
#define B_CS_AABBS         10   // float[6] per segment (VkAabbPositionsKHR)
#define B_CS_DOTS_VERTS    11   // float[3] x 8 per segment
#define B_CS_DOTS_INDICES  12   // uint x 12 per segment
#define B_CS_RECT          13   // uvec4 screen rectangle of all hair (hair_rect.comp; same buffer as B_HAIR_RECT)
#define B_CS_COUNT         14

// ---- descriptor set 0, the wavefront kernels (wave_scan.comp, wave_scatter.comp, wave_resolve.comp) --------
#define B_WV_PATHS         0   // PathState per slot (B_WAVE_PATHS)
#define B_WV_KEYS          1   // uint per slot (B_WAVE_KEYS)
#define B_WV_ORDER         2   // uint per slot (B_WAVE_ORDER)
#define B_WV_HIST          3   // uint per key + 1 (B_WAVE_HIST)
#define B_WV_ACCUM         4   // vec4 per pixel of the tile (B_ACCUM)
#define B_WV_AOV_ACCUM     5   // AovAccum per pixel of the tile (B_AOV_ACCUM)
#define B_WV_COUNTERS      6   // RenderCounters (B_COUNTERS)
#define B_WV_INDIRECT      7   // uint[3]: the next wave's launch size (VkTraceRaysIndirectCommandKHR), by wave_scan
#define B_WV_ADAPTIVE      8   // AdaptivePixel per pixel of the tile (B_ADAPTIVE)
#define B_WV_COUNT         9

// ---- descriptor set 0, adaptive_check.comp (render.adaptive: which pixels have converged) ---------------------
#define B_AD_ACCUM         0   // vec4 per pixel of the tile (B_ACCUM)
#define B_AD_PIXELS        1   // AdaptivePixel per pixel of the tile (B_ADAPTIVE)
#define B_AD_COUNTERS      2   // RenderCounters (B_COUNTERS): counts.y += pixels that converge
#define B_AD_COUNT         3

// Push constants of adaptive_check.comp.
struct AdaptivePush {
  uvec4 size;        // x: width, y: rows of the tile, z: noise threshold (float bits), w: first index of this dispatch
  uvec4 params;      // x: min_spp, yzw unused
};

// Push constants of the wavefront kernels.
struct WavePush {
  uvec4 size;        // x: slots of the wave, y: pixels of the tile, z: samples of the chunk, w: wave_resolve: the
                     // chunk's first sample index (the even ones go into AdaptivePixel.half_sum)
  uvec4 mode;        // wave_resolve: x = 1 to overwrite the accumulation (the frame's first chunk), y: bit 0 to write
                     // the first-hit AOVs, bit 1 render.adaptive (AdaptivePixel), z = radiance clamp (float bits,
                     // 0 = off); w: first index of this
                     // dispatch chunk (ComputeKernel::dispatch)
};

// Push constants of the hair compute passes.
struct HairComputePush {
  uvec4 range;       // skin: strand_count, groom vertex offset, unused, unused; geometry: segment offset, count, mode (GEOM_*), box table first uint (0: none)
  uvec4 extra;       // geometry: x = boxes per segment (GEOM_AABB; 1 = one box per segment), y = first item of this
                     // chunk (its outputs are bound from that item on), zw unused
};

// Push constants of hair_rect.comp: the camera of FrameParams and the vertex range.
struct HairRectPush {
  vec4 cam_pos;
  vec4 cam_right;
  vec4 cam_up;
  vec4 cam_forward;
  uvec4 range;       // vertex count, image width, image height, first index of this dispatch chunk (0-based)
  uvec4 base;        // x: first vertex of the range in B_CS_HAIR_VERTS, yzw unused
};

// ---- TLAS instance masks ---------------------------------------------------------------------------------
HL_CONST MASK_HAIR   = 0x01u;
HL_CONST MASK_OPAQUE = 0x02u;
HL_CONST MASK_ALL    = 0xFFu;

// ---- instance custom index: grooms use [0, HL_MESH_INDEX_BASE), meshes HL_MESH_INDEX_BASE + mesh ---------
HL_CONST HL_MESH_INDEX_BASE = 0x800000u;

// ---- hit-group records in the SBT (instance sbtRecordOffset) -------------------------------------------
HL_CONST HG_MESH       = 0u;  // triangles, mesh.rchit
HL_CONST HG_HAIR_DOTS  = 1u;  // triangles, hair.rchit (DOTS: 4 triangles per segment)
HL_CONST HG_HAIR_AABB  = 2u;  // procedural, round_cone.rint + hair.rchit (emulated LSS)
HL_CONST HG_HAIR_LSS   = 3u;  // native linear swept spheres, hair.rchit, no intersection shader
HL_CONST HG_COUNT      = 4u;

// ---- miss shaders ------------------------------------------------------------------------------------------
HL_CONST MISS_SKY    = 0u;
HL_CONST MISS_SHADOW = 1u;

// ---- GroomGpu.geometry -------------------------------------------------------------------------------------
HL_CONST GEOM_DOTS = 0u;
HL_CONST GEOM_AABB = 1u;     // lss_emulated
HL_CONST GEOM_LSS  = 2u;     // native lss

// ---- HairMaterialGpu.model.x ---------------------------------------------------------------------------------
HL_CONST HAIR_MODEL_CHIANG    = 0u;
HL_CONST HAIR_MODEL_FAR_FIELD = 1u;

// ---- HairMaterialGpu.model.y flags ---------------------------------------------------------------------------
HL_CONST HAIR_FLAG_VARY_MELANIN = 1u;   // sigma_a from melanin per hit (melanin_randomize > 0 or tip_melanin set)

// ---- FrameParams.config.w flags ----------------------------------------------------------------------------
HL_CONST FLAG_SMOOTH_TANGENTS = 1u;
HL_CONST FLAG_HAIR_IN_BVH     = 2u;
HL_CONST FLAG_HAS_MESHES      = 4u;
HL_CONST FLAG_WRITE_AOVS      = 8u;
HL_CONST FLAG_HAIR_RECT       = 16u;  // hair_primary traces only inside B_HAIR_RECT
HL_CONST FLAG_END_CAPS_NONE   = 32u;  // geometry.end_caps "none": lss_emulated round cones without their end
                                      // spheres (open cones), as native LSS END_CAPS_MODE_NONE; clear: "chained"
HL_CONST FLAG_AREA_LIGHTS     = 64u;  // some light can be hit by a ray (sphere, rect, or directional with an angular
                                      // radius): path vertices test the lights against each ray they trace
HL_CONST FLAG_ENV_SAMPLING    = 128u; // the lat-long map is sampled by next-event estimation (B_ENVMAP's CDFs,
                                      // B_ENV_MARGINAL; FrameParams.env_info.w its selection probability)
HL_CONST FLAG_ADAPTIVE        = 256u; // render.adaptive: B_ADAPTIVE keeps each pixel's even-sample sum and count, and
                                      // a pixel adaptive_check.comp marked converged takes no more samples

// ---- light sampling strategies (FrameParams.path.y; render.light_sampling) ------------------------------
HL_CONST LIGHT_SAMPLING_MIS   = 0u;   // next-event estimation and BSDF sampling, power heuristic
HL_CONST LIGHT_SAMPLING_BSDF  = 1u;   // BSDF sampling only (delta lights, which no ray can hit, still by NEE)
HL_CONST LIGHT_SAMPLING_LIGHT = 2u;   // next-event estimation only (the uniform environment, no light, by BSDF)

// ---- LightGpu.info.x -------------------------------------------------------------------------------------
HL_CONST LIGHT_DIRECTIONAL = 0u;
HL_CONST LIGHT_SPHERE      = 1u;      // radius 0: a point light (delta)
HL_CONST LIGHT_RECT        = 2u;

// ---- environment types (FrameParams.env_info.x) --------------------------------------------------------
HL_CONST ENV_UNIFORM = 0u;
HL_CONST ENV_LATLONG = 1u;

// ---- Visibility.kind / payload kind --------------------------------------------------------------------
HL_CONST HIT_NONE = 0u;
HL_CONST HIT_HAIR = 1u;
HL_CONST HIT_MESH = 2u;

HL_CONST ROULETTE_OFF = 0xffffffffu;

struct FrameParams {
  vec4 cam_pos;      // xyz camera position
  vec4 cam_right;    // xyz: right vector scaled to half the sensor width at unit distance
  vec4 cam_up;       // xyz: up vector scaled to half the sensor height at unit distance
  vec4 cam_forward;  // xyz: unit view direction
  uvec4 size;        // width, height, spp_total, sample_offset (first sample index of this batch)
  uvec4 config;      // spp_in_batch, max_bounces (hair paths), max_opaque_bounces, flags
  uvec4 counts;      // num_lights, num_grooms, num_meshes, seed
  vec4 env_radiance; // uniform environment radiance rgb (also a multiplier of the lat-long map), w unused
  uvec4 env_info;    // type, width, height, w: probability that next-event estimation picks the environment
                     // (float bits; 0 unless FLAG_ENV_SAMPLING)
  vec4 misc;         // x: hair ray-offset fraction of thickness (0.1), y: ray offset relative to the hit's own magnitude
                     // (ray_offset.glsl), z: radiance clamp (0 = off), w: env rotation (radians about +z)
  uvec4 path;        // x: Russian roulette start bounce (ROULETTE_OFF = never), y: LIGHT_SAMPLING_*, z: adaptive
                     // min_spp, w: adaptive noise threshold (float bits)
  vec4 bounds_min;   // the scene's bounds in render space (the wavefront loop's sort key): min xyz, w unused
  vec4 bounds_scale; // 1 / extent per axis xyz, w unused
};

// Push constants of every pass.
struct PushConstants {
  uvec4 batch;       // x: index of the first sample of this batch, y: samples in this batch, z: pass-specific,
                     // w: first row of the tile traced (the launch covers rows w .. w + launch height - 1)
  uvec4 wave;        // pathtrace_wave: x slots of the wave, y pixels of the tile, z the wave's depth (0 = camera
                     // rays, in slot order; later waves read B_WAVE_ORDER), w unused
};

// The sort key of a wavefront ray: its direction octant (3 bits) above the Morton code of its origin's cell, the
// scene's bounds (FrameParams.bounds_*) cut into 2^WAVE_CELL_BITS cells per axis. docs/PERFORMANCE.md has the
// sweep that chose 4 (finer cells and direction bins gain nothing more on lavapipe).
HL_CONST WAVE_CELL_BITS = 4u;
HL_CONST WAVE_KEYS = 8u << (3u * WAVE_CELL_BITS);
HL_CONST WAVE_KEY_DEAD = 0xffffffffu;
HL_CONST WAVE_LAUNCH_WIDTH = 4096u;  // a wave's launch: rows of this many paths (the last row partly)

// One path of the wavefront loop, between two waves.
struct PathState {
  vec4 origin_alpha; // the next ray's origin xyz; w: alpha (1 once the path has hit something)
  vec4 dir;          // the next ray's direction xyz, w: the BSDF's density of it (0: a camera ray; MIS)
  vec4 radiance;     // L rgb so far, w unused
  vec4 beta;         // throughput rgb, w unused
  uvec4 info;        // x: random-number state, y: bounce limit, z: 1 while the path goes on, w unused
  vec4 aov_albedo_rough;  // this path's first-hit AOVs (AovAccum.albedo_rough)
  vec4 aov_spec_count;    // (AovAccum.spec_count)
  vec4 aov_normal;        // (AovAccum.normal)
};

struct RenderCounters {
  uvec4 counts;      // x: path samples whose radiance was NaN or infinite (replaced by 0), y: pixels that have
                     // converged (render.adaptive), zw unused
};

// One pixel's adaptive-sampling state (render.adaptive). Its error estimate is Cycles' two-buffer one: the
// pixel's mean I of all its samples against the mean A of its even-indexed samples,
// (|I.r - A.r| + |I.g - A.g| + |I.b - A.b|) / (1e-4 + sqrt(I.r + I.g + I.b)); a pixel converges once it and its four
// neighbours (within the tile) are below the noise threshold after at least min_spp samples.
struct AdaptivePixel {
  vec4 half_sum;     // sum of the pixel's samples of even index: rgb, w unused
  uvec4 state;       // x: samples taken, y: 1 once converged, zw unused
};

struct Visibility {
  vec4 normal_depth; // world-space normal xyz, depth (distance along the camera ray; 0 when no hit)
  uvec4 ids;         // kind (HIT_*), primitive id (segment id within its groom / triangle id), model id, unused
};

struct AovAccum {
  vec4 albedo_rough; // sum over samples: first-hit albedo rgb, roughness
  vec4 spec_count;   // sum over samples: first-hit specular albedo rgb, number of first hits
  vec4 normal;       // sum over samples: first-hit shading normal xyz (world; the denoiser's normal guide), w unused
};

// Skinning record of one strand root, 16 bytes as the seed's hairRootSkinningInfo_t.
struct HairRootSkin {
  uint triangle;     // triangle index in the skin mesh
  uint barycentrics; // unorm16 x | unorm16 y << 16; z = 1 - x - y
  uint normal;       // octahedral unit normal of the rest triangle, snorm16 x | snorm16 y << 16
  uint tangent;      // octahedral unit tangent of the rest triangle, same packing
};

struct SegmentRef {
  uint first_vertex; // global index of the segment's first vertex in B_HAIR_VERTS (second is +1)
  uint strand;       // strand index within its groom
  uint groom;        // groom index
  uint segment;      // segment index within its groom in asset order (what hair.primitive_id reports)
};

struct GroomGpu {
  uvec4 offsets;     // vertex_offset, segment_offset (into B_HAIR_SEGMENTS), segment_count, material index
  uvec4 info;        // geometry (GEOM_*), boxes per segment (lss_emulated split boxes, else 1), box table count, box table first uint
                     // native LSS (GEOM_LSS): z = live primitive count when some segments are dead (radius 0 at both
                     // ends, left out of the BLAS), w = first uint of the primitive -> segment table (one uint per
                     // primitive: the segment, local to the groom); z = 0: primitive = segment
};

// Lookdev controls (hair_material.glsl turns a record into per-strand HairParams at hit time):
// with HAIR_FLAG_VARY_MELANIN set, sigma_a is recomputed per hit from the melanin fields (root -> tip blend along
// the strand parameter, per-strand jitter of the pigment amount) plus tint_sigma_a; without it sigma_a is used as
// it is (it already includes the tint). Roughness jitter applies whenever lookdev.z > 0.
struct HairMaterialGpu {
  vec4 sigma_a;      // absorption coefficient rgb (per unit of fibre radius, as in Chiang 2016; tint included), w unused
  vec4 rough;        // beta_m, beta_n (longitudinal/azimuthal roughness), alpha (cuticle tilt, radians), eta
  vec4 lobe_mult;    // R, TT, TRT multipliers (1 = physical), w unused
  uvec4 model;       // x: HAIR_MODEL_*, y: HAIR_FLAG_* bits, zw unused
  vec4 melanin;      // x: melanin at the root, y: melanin at the tip (= x without a gradient), z: redness, w unused
  vec4 tint_sigma_a; // xyz: absorption the tint adds (Chiang colour fit of the tint), w unused
  vec4 lookdev;      // x: coat (R-lobe longitudinal roughness scale 1 - coat), y: melanin_randomize,
                     // z: roughness_randomize, w unused
};

struct MeshGpu {
  uvec4 offsets;     // first index (into B_MESH_INDICES), vertex offset, triangle count, unused
  vec4 albedo;       // Lambert albedo rgb, w unused
};

// One light (scene.json "lights", render space). Next-event estimation picks one light, or the environment, per
// path vertex with probability proportional to its power (select); the probabilities of all lights and of the
// environment sum to 1.
struct LightGpu {
  vec4 direction;    // directional: unit direction to the light, w = cos(angular radius) (1 = delta);
                     // rect: unit normal of the emitting face, w = 1 if both faces emit; sphere: unused
  vec4 irradiance;   // directional: irradiance at normal incidence rgb (a cone of radiance irradiance / solid
                     // angle); sphere of radius 0: intensity rgb (W/sr); sphere and rect: radiance rgb;
                     // w: the probability that next-event estimation picks this light
  vec4 position;     // sphere: centre xyz, radius w; rect: centre xyz, area w
  vec4 axis_u;       // rect: half the width along its width direction xyz, w unused
  vec4 axis_v;       // rect: half the height along its height direction xyz (cross(axis_u, axis_v) along the normal)
  uvec4 info;        // x: LIGHT_*, yzw unused
};

// Probe of the environment's importance sampling: mode 0 samples a direction from two uniforms, mode 1 evaluates
// the density and the looked-up radiance of a given direction.
struct EnvProbeIn {
  vec4 q;            // mode 0: uniforms xy in [0, 1); mode 1: direction xyz (unit)
  uvec4 mode;        // x: 0 = sample, 1 = pdf of q.xyz; yzw unused
};

struct EnvProbeOut {
  vec4 dir_pdf;      // the direction (sampled or given) xyz, its density in solid angle w (mode 0: as env_sample returned)
  vec4 radiance_pdf; // the map's radiance there rgb (no multiplier), w: env_pdf(dir) re-evaluated
};

struct EnvProbePush {
  uvec4 size;        // x: queries, y: map width, z: map height, w: first query of this dispatch
  vec4 params;       // x: rotation (radians about +z), yzw unused
};

// Probe of the round-cone (emulated LSS) intersection: the same GLSL function the intersection shader runs.
struct ProbeRay {
  vec4 origin;       // xyz, w = tmin
  vec4 direction;    // xyz (need not be unit), w = tmax
  vec4 p0;           // first sphere centre xyz, radius w
  vec4 p1;           // second sphere centre xyz, radius w
};

struct ProbeHit {
  vec4 result;       // x: t, y: u, z: 1 if hit else 0, w: u recomputed from the hit point and the two spheres
                     // (round_cone_u_at, what hair.rchit uses for native LSS hits); all 0 on a miss
  vec4 normal;       // unit surface normal at the hit xyz, w unused
};

// Push constants of lss_probe.comp.
struct ProbePush {
  uint count;        // rays
  uint flags;        // FLAG_END_CAPS_NONE: intersect open cones (geometry.end_caps "none")
  uint pad0, pad1;
};

// Probe of the hair BSDF (bsdf_hair.glsl, the code hair.rchit uses): one query per element.
struct BsdfProbeIn {
  vec4 wo_h;         // wo xyz (local hair frame, x = tangent, unit), w = h in [-1, 1]
  vec4 wi;           // wi xyz (mode 0), w = strand parameter v in [0, 1] when mode.z > 0
  vec4 u;            // four uniforms in [0, 1) (mode 1)
  uvec4 mode;        // x: 0 = eval + pdf of the given wi, 1 = sample; y: material record (0 with one);
                     // z: 0 = hair_params_from(record), g + 1 = hair_params_at(record, strand = w, groom = g,
                     // v = wi.w) (the per-strand lookdev parameters a render hit would use)
};

struct BsdfProbeOut {
  vec4 f_pdf;        // f(wo, wi) rgb (no cosine), pdf (solid angle); mode 1: of the sampled wi, pdf as returned
  vec4 wi_valid;     // wi xyz (given or sampled), w = 1 if valid (mode 1: hair_sample returned true)
  vec4 weight_pdf;   // f |cos theta_i| / pdf rgb; w = hair_pdf(wo, wi) re-evaluated (mode 1 consistency check)
  vec4 albedo;       // hair_albedo_approx rgb, w = hair_specular_albedo_approx().x
};

#ifdef __cplusplus
static_assert(sizeof(FrameParams) == 208, "FrameParams layout");
static_assert(sizeof(PushConstants) == 32, "PushConstants layout");
static_assert(sizeof(PathState) == 128, "PathState layout");
static_assert(sizeof(WavePush) == 32, "WavePush layout");
static_assert(sizeof(RenderCounters) == 16, "RenderCounters layout");
static_assert(sizeof(Visibility) == 32, "Visibility layout");
static_assert(sizeof(AdaptivePixel) == 32, "AdaptivePixel layout");
static_assert(sizeof(AdaptivePush) == 32, "AdaptivePush layout");
static_assert(sizeof(AovAccum) == 48, "AovAccum layout");
static_assert(sizeof(SegmentRef) == 16, "SegmentRef layout");
static_assert(sizeof(HairRootSkin) == 16, "HairRootSkin layout");
static_assert(sizeof(HairComputePush) == 32, "HairComputePush layout");
static_assert(sizeof(HairRectPush) == 96, "HairRectPush layout");
static_assert(sizeof(GroomGpu) == 32, "GroomGpu layout");
static_assert(sizeof(HairMaterialGpu) == 112, "HairMaterialGpu layout");
static_assert(sizeof(MeshGpu) == 32, "MeshGpu layout");
static_assert(sizeof(LightGpu) == 96, "LightGpu layout");
static_assert(sizeof(ProbeRay) == 64, "ProbeRay layout");
static_assert(sizeof(ProbeHit) == 32, "ProbeHit layout");
static_assert(sizeof(ProbePush) == 16, "ProbePush layout");
static_assert(sizeof(BsdfProbeIn) == 64, "BsdfProbeIn layout");
static_assert(sizeof(BsdfProbeOut) == 64, "BsdfProbeOut layout");
static_assert(sizeof(EnvProbeIn) == 32, "EnvProbeIn layout");
static_assert(sizeof(EnvProbeOut) == 32, "EnvProbeOut layout");
static_assert(sizeof(EnvProbePush) == 32, "EnvProbePush layout");
}  // namespace hl
#endif

#endif  // HAIRLOOK_HOST_DEVICE_H
