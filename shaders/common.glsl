// Resources of the ray-tracing pipeline (set 0) and the payloads passed between stages.
#ifndef HAIRLOOK_COMMON_GLSL
#define HAIRLOOK_COMMON_GLSL

#include "host_device.h"

layout(set = 0, binding = B_TLAS) uniform accelerationStructureEXT tlas;
layout(set = 0, binding = B_FRAME, std140) uniform FrameBlock { FrameParams frame; };
layout(set = 0, binding = B_ACCUM, std430) buffer AccumBlock { vec4 accum[]; };
layout(set = 0, binding = B_AOV_ACCUM, std430) buffer AovBlock { AovAccum aov_accum[]; };
layout(set = 0, binding = B_VIS, std430) buffer VisBlock { Visibility vis[]; };
layout(set = 0, binding = B_HAIR_VERTS, std430) readonly buffer HairVertBlock { vec4 hair_verts[]; };
layout(set = 0, binding = B_HAIR_TANGENTS, std430) readonly buffer HairTanBlock { vec4 hair_tangents[]; };
layout(set = 0, binding = B_HAIR_SEGMENTS, std430) readonly buffer SegBlock { SegmentRef hair_segments[]; };
layout(set = 0, binding = B_GROOMS, std430) readonly buffer GroomBlock { GroomGpu grooms[]; };
layout(set = 0, binding = B_HAIR_MATERIALS, std430) readonly buffer HairMatBlock { HairMaterialGpu hair_materials[]; };
layout(set = 0, binding = B_MESH_VERTS, std430) readonly buffer MeshVertBlock { vec4 mesh_verts[]; };
layout(set = 0, binding = B_MESH_NORMALS, std430) readonly buffer MeshNrmBlock { vec4 mesh_normals[]; };
layout(set = 0, binding = B_MESH_INDICES, std430) readonly buffer MeshIdxBlock { uint mesh_indices[]; };
layout(set = 0, binding = B_MESHES, std430) readonly buffer MeshBlock { MeshGpu meshes[]; };
layout(set = 0, binding = B_LIGHTS, std430) readonly buffer LightBlock { LightGpu lights[]; };
layout(set = 0, binding = B_ENVMAP, std430) readonly buffer EnvBlock { vec4 env_texels[]; };
layout(set = 0, binding = B_ENV_MARGINAL, std430) readonly buffer EnvMarginalBlock { float env_marginal[]; };
layout(set = 0, binding = B_HAIR_RECT, std430) readonly buffer HairRectBlock { uvec4 hair_rect; };
layout(set = 0, binding = B_COUNTERS, std430) buffer CountersBlock { RenderCounters counters; };
layout(set = 0, binding = B_ADAPTIVE, std430) buffer AdaptiveBlock { AdaptivePixel adaptive_px[]; };

layout(push_constant) uniform PushBlock { PushConstants pc; };

// uint w of the segment buffer seen as a uint array (accel.cpp appends the box tables there, 4 per SegmentRef).
uint seg_word(uint w) {
  SegmentRef r = hair_segments[w >> 2u];
  const uint c = w & 3u;
  return c == 0u ? r.first_vertex : c == 1u ? r.strand : c == 2u ? r.groom : r.segment;
}

// lss_emulated split boxes (GroomGpu.info.y = boxes per segment > 1): the segment of BLAS primitive `prim`
// (local to the groom) << 2 | the box's index along it, from the box table (info.z > 0) or in segment order.
uint split_box_word(GroomGpu groom, uint prim) {
  const uint split = max(groom.info.y, 1u);
  return groom.info.z > 0u ? seg_word(groom.info.w + prim) : ((prim / split) << 2u) | (prim % split);
}

// Radiance-ray payload: what the closest-hit shaders found; shading happens in the ray-generation shader.
struct HitPayload {
  vec4 normal_t;    // world shading normal (hair: outward surface normal), hit distance t
  vec4 tangent_u;   // hair: world tangent (smooth or per segment), u along the segment; mesh: geometric normal
  uvec4 ids;        // kind (HIT_*), hair: index into hair_segments / mesh: triangle, groom or mesh index, geometry
  vec4 position;    // world hit point computed from the primitive (mesh: barycentric interpolation of its vertices;
                    // round cone / LSS: the tangent sphere's surface point; DOTS: origin + t dir), w: the magnitude
                    // its float error scales with (ray_offset.glsl)
};

#define PAYLOAD_RADIANCE 0
#define PAYLOAD_SHADOW 1

#endif
