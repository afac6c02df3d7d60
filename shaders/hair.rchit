#version 460
#extension GL_EXT_ray_tracing : require
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "round_cone.glsl"

// One closest-hit for every hair geometry: DOTS triangles, emulated LSS boxes and native LSS. Segment data comes
// from our own buffers, so no GLSL LSS built-ins are needed (the shader runs on devices without the extension).
layout(location = PAYLOAD_RADIANCE) rayPayloadInEXT HitPayload payload;
hitAttributeEXT vec2 attribs;  // emulated LSS: x = u along the segment (boxes of several segments: y = segment
                               // offset in the box); DOTS: triangle barycentrics; native LSS: not read (u is
                               // recomputed from the geometry)

void main() {
  const uint g = gl_InstanceCustomIndexEXT;
  GroomGpu groom = grooms[g];
  const uint geometry = groom.info.x;
  uint local = geometry == GEOM_DOTS ? uint(gl_PrimitiveID) / 4u : uint(gl_PrimitiveID);
  const uint split = max(groom.info.y, 1u);
  if (geometry == GEOM_AABB && split > 1u) {
    // lss_emulated boxes split along their segment (round_cone.rint): in segment order or from the box table
    local = split_box_word(groom, local) >> 2u;
  } else if (geometry == GEOM_AABB && groom.info.z > 0u) {
    // lss_emulated boxes of several segments (round_cone.rint): the box's first segment + the offset in y
    local = seg_word(groom.info.w + local) + uint(attribs.y + 0.5);
  } else if (geometry == GEOM_LSS && groom.info.z > 0u) {
    // native LSS with dead (zero-radius) segments left out of the BLAS: primitive -> segment table (accel.cpp)
    local = seg_word(groom.info.w + local);
  }
  const uint si = groom.offsets.y + local;
  SegmentRef seg = hair_segments[si];
  vec4 p0 = hair_verts[seg.first_vertex];
  vec4 p1 = hair_verts[seg.first_vertex + 1u];
  vec3 rd = gl_ObjectRayDirectionEXT;
  vec3 hit = gl_ObjectRayOriginEXT + rd * gl_HitTEXT;
  vec3 axis = p1.xyz - p0.xyz;
  float len2 = dot(axis, axis);
  vec3 t_seg = len2 > 0.0 ? axis * inversesqrt(len2) : vec3(0.0, 0.0, 1.0);

  float u;
  vec3 n;
  if (geometry == GEOM_DOTS) {
    // The quads pass through the axis: u is the projection on it, the normal faces the ray across the fibre.
    u = len2 > 0.0 ? clamp(dot(hit - p0.xyz, axis) / len2, 0.0, 1.0) : 0.0;
    vec3 v = -rd - dot(-rd, t_seg) * t_seg;
    n = dot(v, v) > 1e-20 ? normalize(v) : normalize(cross(t_seg, abs(t_seg.x) < 0.9 ? vec3(1, 0, 0) : vec3(0, 1, 0)));
  } else {
    // Emulated LSS: the u the intersection found. Native LSS: u from the hit point and the segment's two spheres
    // (the tangency parameter, as the emulation computes it), not from the hit attribute, whose meaning along
    // a tapered segment is the hardware's; the normal follows from u either way.
    u = geometry == GEOM_LSS ? round_cone_u_at(hit, p0, p1) : clamp(attribs.x, 0.0, 1.0);
    n = round_cone_normal(hit, p0, p1, u);
  }
  vec3 tangent = t_seg;
  if ((frame.config.w & FLAG_SMOOTH_TANGENTS) != 0u) {
    vec3 ts = mix(hair_tangents[seg.first_vertex].xyz, hair_tangents[seg.first_vertex + 1u].xyz, u);
    if (dot(ts, ts) > 1e-12) tangent = normalize(ts);
  }
  // The hit point on the fibre's surface: the touching swept sphere's centre plus radius along the normal (round
  // cones and LSS), so its error scales with the strand's own coordinates, not with the ray's length; DOTS quads
  // have no surface to project to (origin + t dir, whose error scales with the ray's length as well).
  vec3 p_hit;
  float p_scale;
  if (geometry == GEOM_DOTS) {
    p_hit = hit;
    p_scale = max(max(abs(gl_ObjectRayOriginEXT.x), abs(gl_ObjectRayOriginEXT.y)), abs(gl_ObjectRayOriginEXT.z)) +
              gl_HitTEXT * length(rd);
  } else {
    p_hit = mix(p0.xyz, p1.xyz, u) + n * mix(p0.w, p1.w, u);
    p_scale = 0.0;
  }
  mat3 o2w = mat3(gl_ObjectToWorldEXT);
  payload.position = vec4(gl_ObjectToWorldEXT * vec4(p_hit, 1.0), p_scale);
  payload.normal_t = vec4(normalize(o2w * n), gl_HitTEXT);
  payload.tangent_u = vec4(normalize(o2w * tangent), u);
  payload.ids = uvec4(HIT_HAIR, si, g, geometry);
}
