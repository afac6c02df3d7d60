#version 460
#extension GL_GOOGLE_include_directive : require
// Skinning: each strand follows its root's triangle rigidly, in the root's tangent frame. F_rest is decoded from
// the strand's root record; F_def is the deformed triangle's frame (T = normalize(v1 - v0), N = face normal) passed
// through the same octahedral encoding, so the rest pose reproduces the input bit for bit. Every vertex moves as
//   x' = r_def + F_def F_rest^T (x - r_rest),   r = the root's barycentric point on the rest / deformed triangle.
// One invocation per strand; writes the groom's part of the vertex cache, from which the BLAS is then built.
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

// Octahedral unit-vector encoding, snorm16 x | snorm16 y << 16 (the root record's normal and tangent).
vec2 sign_not_zero(vec2 v) { return vec2(v.x >= 0.0 ? 1.0 : -1.0, v.y >= 0.0 ? 1.0 : -1.0); }
uint oct_encode(vec3 n) {
  vec2 p = n.xy / max(abs(n.x) + abs(n.y) + abs(n.z), 1e-30);
  if (n.z < 0.0) p = (1.0 - abs(p.yx)) * sign_not_zero(p);
  return packSnorm2x16(p);
}
vec3 oct_decode(uint u) {
  vec2 e = unpackSnorm2x16(u);
  vec3 n = vec3(e, 1.0 - abs(e.x) - abs(e.y));
  float t = max(-n.z, 0.0);
  n.x += n.x >= 0.0 ? -t : t;
  n.y += n.y >= 0.0 ? -t : t;
  return normalize(n);
}
// Columns (T, B, N) with T made orthogonal to N and B = N x T.
mat3 frame_of(vec3 n, vec3 t) {
  t = normalize(t - dot(t, n) * n);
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
  const vec3 n_def = normalize(cross(b2 - a2, c2 - a2)), t_def = normalize(b2 - a2);
  const mat3 f_rest = frame_of(oct_decode(k.normal), oct_decode(k.tangent));
  const mat3 f_def = frame_of(oct_decode(oct_encode(n_def)), oct_decode(oct_encode(t_def)));
  const mat3 r = f_def * transpose(f_rest);
  const vec3 root = w.x * a + w.y * b + w.z * c;
  const vec3 root2 = w.x * a2 + w.y * b2 + w.z * c2;
  for (uint v = strand_first[s]; v < strand_first[s + 1u]; ++v) {
    const vec4 p = rest[v];
    verts[pc.range.y + v] = vec4(root2 + r * (p.xyz - root), p.w);
    const vec4 t = rest_tangents[v];
    tangents[pc.range.y + v] = vec4(r * t.xyz, t.w);
  }
}
