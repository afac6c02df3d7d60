#version 460
#extension GL_GOOGLE_include_directive : require
// Build inputs of a hair BLAS from the (possibly skinned) vertex cache, one invocation per segment:
//   GEOM_AABB: the segment's round-cone bounds (both radii 0 -> a zero-volume box, see below), with
//              extra.x = split > 1 one invocation per box of 1/split of a segment (from the box table when
//              range.w != 0, else box i is part i % split of segment i / split),
//              or with a box table (range.w != 0) one invocation per box of several segments of a strand;
//   GEOM_DOTS: two orthogonal quads through the axis, half-widths = the vertex radii (8 vertices, 4 triangles).
// Native LSS needs nothing: its BLAS reads the vertex cache directly.
// A groom's outputs may be written in chunks (accel.cpp, when they exceed one storage-buffer binding): item i =
// extra.y + the invocation index, and the output buffers are bound from the chunk's first item (index `o`).
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_CS_HAIR_VERTS, std430) readonly buffer Verts { vec4 verts[]; };
layout(set = 0, binding = B_CS_SEGMENTS, std430) readonly buffer Segs { SegmentRef segs[]; };
layout(set = 0, binding = B_CS_AABBS, std430) writeonly buffer Aabbs { float aabbs[]; };
layout(set = 0, binding = B_CS_DOTS_VERTS, std430) writeonly buffer DotsVerts { float dots_verts[]; };
layout(set = 0, binding = B_CS_DOTS_INDICES, std430) writeonly buffer DotsIdx { uint dots_indices[]; };
layout(push_constant) uniform Push { HairComputePush pc; };

// uint w of the segment buffer seen as a uint array (box tables live there, packed 4 per record)
uint seg_word(uint w) {
  SegmentRef r = segs[w >> 2u];
  const uint c = w & 3u;
  return c == 0u ? r.first_vertex : c == 1u ? r.strand : c == 2u ? r.groom : r.segment;
}

void main() {
  const uint o = gl_GlobalInvocationID.x;
  const uint i = pc.extra.y + o;
  if (i >= pc.range.y) return;
  const uint split = max(pc.extra.x, 1u);
  if (pc.range.z == GEOM_AABB && pc.range.w != 0u && split == 1u) {
    // Box i of a box table (accel.cpp): segments [first, end) of the groom, consecutive vertices of one strand;
    // the box of their round cones is the box of all their vertex spheres.
    const uint first = seg_word(pc.range.w + i), end = seg_word(pc.range.w + i + 1u);
    const uint v0 = segs[pc.range.x + first].first_vertex;
    vec3 lo = vec3(3.0e38), hi = vec3(-3.0e38);
    float rmax = 0.0;
    for (uint v = v0; v <= v0 + (end - first); ++v) {
      const vec4 p = verts[v];
      lo = min(lo, p.xyz - p.w);
      hi = max(hi, p.xyz + p.w);
      rmax = max(rmax, p.w);
    }
    if (rmax <= 0.0) hi = lo = verts[v0].xyz;   // a dead box: see below
    aabbs[6u * o + 0u] = lo.x; aabbs[6u * o + 1u] = lo.y; aabbs[6u * o + 2u] = lo.z;
    aabbs[6u * o + 3u] = hi.x; aabbs[6u * o + 4u] = hi.y; aabbs[6u * o + 5u] = hi.z;
    return;
  }
  // split boxes: box i is k of `split` along its segment, in segment order (i / split) or from the box table
  const uint word = pc.range.z == GEOM_AABB && split > 1u && pc.range.w != 0u ? seg_word(pc.range.w + i)
                                                                             : ((i / split) << 2u) | (i % split);
  SegmentRef s = segs[pc.range.x + (pc.range.z == GEOM_AABB ? word >> 2u : i)];
  vec4 a = verts[s.first_vertex];
  vec4 b = verts[s.first_vertex + 1u];
  if (pc.range.z == GEOM_AABB) {
    if (split > 1u) {
      // Box k of `split` along the segment: the spheres of the swept sphere at u = k / split and (k + 1) / split
      // bound every point of the round cone whose tangency parameter lies between them (round_cone.rint reports
      // a hit from the box that holds its u). The end boxes hold the end caps.
      const uint k = word & 3u;
      const vec4 a0 = a, b0 = b;
      a = mix(a0, b0, float(k) / float(split));
      b = k + 1u == split ? b0 : mix(a0, b0, float(k + 1u) / float(split));
    }
    vec3 lo = min(a.xyz - a.w, b.xyz - b.w);
    vec3 hi = max(a.xyz + a.w, b.xyz + b.w);
    // Both radii 0 (a segment LOD dropped but kept for topology): a zero-volume box at its first vertex that the
    // round-cone test rejects. (A NaN min.x would make the box inactive per the spec, but lavapipe's builder
    // propagates the NaN into its parents' bounds, which changes what neighbouring live segments' rays find.)
    if (a.w <= 0.0 && b.w <= 0.0) hi = lo = a.xyz;
    aabbs[6u * o + 0u] = lo.x; aabbs[6u * o + 1u] = lo.y; aabbs[6u * o + 2u] = lo.z;
    aabbs[6u * o + 3u] = hi.x; aabbs[6u * o + 4u] = hi.y; aabbs[6u * o + 5u] = hi.z;
    return;
  }
  vec3 t = b.xyz - a.xyz;
  t = dot(t, t) > 0.0 ? normalize(t) : vec3(0.0, 0.0, 1.0);
  // Side vectors: a unit vector orthogonal to t and t x side.
  vec3 s1 = abs(t.x) < 0.9 ? vec3(0.0, -t.z, t.y) : vec3(t.z, 0.0, -t.x);
  s1 = normalize(s1);
  vec3 s2 = cross(t, s1);
  for (uint q = 0u; q < 2u; ++q) {
    const vec3 side = q == 0u ? s1 : s2;
    for (uint e = 0u; e < 2u; ++e) {
      const vec4 c = e == 0u ? a : b;
      for (uint k = 0u; k < 2u; ++k) {
        const vec3 p = c.xyz + (k == 0u ? -c.w : c.w) * side;
        const uint ov = 3u * (8u * o + 4u * q + 2u * e + k);
        dots_verts[ov] = p.x; dots_verts[ov + 1u] = p.y; dots_verts[ov + 2u] = p.z;
      }
    }
    // vertices of quad q: a-, a+, b-, b+ (indices into the groom's whole vertex buffer)
    const uint v = 8u * i + 4u * q;
    const uint oi = 12u * o + 6u * q;
    dots_indices[oi] = v; dots_indices[oi + 1u] = v + 1u; dots_indices[oi + 2u] = v + 3u;
    dots_indices[oi + 3u] = v; dots_indices[oi + 4u] = v + 3u; dots_indices[oi + 5u] = v + 2u;
  }
}
