#version 460
#extension GL_GOOGLE_include_directive : require
// Skinning: each strand follows its root's triangle rigidly. The rotation is the one that takes the rest
// triangle's frame (T = first edge, N = face normal, B = N x T) to the deformed triangle's frame; the root moves
// with its barycentric point. One invocation per strand; writes the groom's part of the vertex cache, from which
// the BLAS is then built.
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_CS_HAIR_VERTS, std430) writeonly buffer Verts { vec4 verts[]; };
layout(set = 0, binding = B_CS_HAIR_TANGENTS, std430) writeonly buffer Tans { vec4 tangents[]; };
layout(set = 0, binding = B_CS_REST_VERTS, std430) readonly buffer Rest { vec4 rest[]; };
layout(set = 0, binding = B_CS_REST_TANGENTS, std430) readonly buffer RestT { vec4 rest_tangents[]; };
layout(set = 0, binding = B_CS_STRANDS, std430) readonly buffer Strands { uint strand_first[]; };
layout(set = 0, binding = B_CS_SKIN, std430) readonly buffer Skin { HairRootSkin skin[]; };
layout(set = 0, binding = B_CS_MESH_REST, std430) readonly buffer MeshRest { vec4 mesh_rest[]; };
layout(set = 0, binding = B_CS_MESH_DEFORMED, std430) readonly buffer MeshDef { vec4 mesh_def[]; };
layout(set = 0, binding = B_CS_MESH_INDICES, std430) readonly buffer MeshIdx { uint mesh_indices[]; };
layout(push_constant) uniform Push { HairComputePush pc; };

mat3 triangle_frame(vec3 a, vec3 b, vec3 c) {
  vec3 t = normalize(b - a);
  vec3 n = normalize(cross(b - a, c - a));
  return mat3(t, cross(n, t), n);
}

void main() {
  const uint s = gl_GlobalInvocationID.x;
  if (s >= pc.range.x) return;
  HairRootSkin k = skin[s];
  const uint i0 = mesh_indices[3u * k.triangle], i1 = mesh_indices[3u * k.triangle + 1u],
             i2 = mesh_indices[3u * k.triangle + 2u];
  const vec2 bxy = unpackUnorm2x16(k.barycentrics);
  const vec3 w = vec3(bxy, 1.0 - bxy.x - bxy.y);
  const vec3 a = mesh_rest[i0].xyz, b = mesh_rest[i1].xyz, c = mesh_rest[i2].xyz;
  const vec3 a2 = mesh_def[i0].xyz, b2 = mesh_def[i1].xyz, c2 = mesh_def[i2].xyz;
  const mat3 r = triangle_frame(a2, b2, c2) * transpose(triangle_frame(a, b, c));
  const vec3 root = w.x * a + w.y * b + w.z * c;
  const vec3 root2 = w.x * a2 + w.y * b2 + w.z * c2;
  for (uint v = strand_first[s]; v < strand_first[s + 1u]; ++v) {
    const vec4 p = rest[v];
    verts[pc.range.y + v] = vec4(root2 + r * (p.xyz - root), p.w);
    const vec4 t = rest_tangents[v];
    tangents[pc.range.y + v] = vec4(r * t.xyz, t.w);
  }
}
