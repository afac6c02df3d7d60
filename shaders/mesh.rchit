#version 460
#extension GL_EXT_ray_tracing : require
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(location = PAYLOAD_RADIANCE) rayPayloadInEXT HitPayload payload;
hitAttributeEXT vec2 bary;

void main() {
  const uint m = gl_InstanceCustomIndexEXT - HL_MESH_INDEX_BASE;
  MeshGpu mesh = meshes[m];
  const uint base = mesh.offsets.x + 3u * uint(gl_PrimitiveID);
  const uint i0 = mesh_indices[base] + mesh.offsets.y;
  const uint i1 = mesh_indices[base + 1u] + mesh.offsets.y;
  const uint i2 = mesh_indices[base + 2u] + mesh.offsets.y;
  vec3 a = mesh_verts[i0].xyz, b = mesh_verts[i1].xyz, c = mesh_verts[i2].xyz;
  vec3 w = vec3(1.0 - bary.x - bary.y, bary.x, bary.y);
  // The hit point from the triangle itself (on its plane up to rounding, wherever the ray came from) and the
  // magnitude of its vertices along the normal, which its error scales with (ray_offset.glsl).
  const vec3 p_obj = w.x * a + w.y * b + w.z * c;
  const vec3 p_abs = abs(w.x * a) + abs(w.y * b) + abs(w.z * c);
  mat3 o2w = mat3(gl_ObjectToWorldEXT);
  vec3 ng = normalize(o2w * cross(b - a, c - a));
  vec3 ns = o2w * (w.x * mesh_normals[i0].xyz + w.y * mesh_normals[i1].xyz + w.z * mesh_normals[i2].xyz);
  ns = dot(ns, ns) > 0.0 ? normalize(ns) : ng;
  // Double-sided: both normals face the incoming ray.
  if (dot(ng, gl_WorldRayDirectionEXT) > 0.0) ng = -ng;
  if (dot(ns, ng) < 0.0) ns = -ns;
  payload.normal_t = vec4(ns, gl_HitTEXT);
  payload.tangent_u = vec4(ng, 0.0);
  payload.ids = uvec4(HIT_MESH, uint(gl_PrimitiveID), m, 0u);
  payload.position = vec4(gl_ObjectToWorldEXT * vec4(p_obj, 1.0), dot(abs(ng), o2w * p_abs));
}
