#version 460
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
// The screen rectangle of the skinned grooms' hair, from the vertex cache after skinning, one invocation per
// vertex (static grooms get theirs from their vertices on the CPU, renderer.cpp groom_screen_rect). The hair-only visibility pass
// (hair_primary.rgen) traces only pixels inside the rectangle, as the seed does.
//
// Conservative: a round cone lies inside the convex hull of its two end spheres, and when both spheres are in
// front of the camera the projection of that hull lies inside the convex hull of the two spheres' projections.
// Each sphere (centre q relative to the camera, radius r) is bounded in NDC by the extremes of
// (dot(q, a) +- r |a|) / (depth +- r) for a = right / |right|^2 (resp. up), since the depth of every point of the
// sphere lies in [depth - r, depth + r] > 0. A sphere that reaches the camera plane makes the whole frame the
// rectangle. Boxes are clamped to the frame, never dropped, so that a segment between two off-screen ends that
// crosses the frame is still covered.
//
// The rectangle is stored as (min x, min y, ~max x, ~max y) so that one fill with 0xffffffff initialises it and
// atomicMin reduces all four; min > max (the initial value) is the empty rectangle.
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_CS_HAIR_VERTS, std430) readonly buffer Verts { vec4 verts[]; };
layout(set = 0, binding = B_CS_RECT, std430) buffer Rect { uint rect[]; };
layout(push_constant) uniform Push { HairRectPush pc; };

void main() {
  const uint i = pc.range.w + gl_GlobalInvocationID.x;
  const uint w = pc.range.y, h = pc.range.z;
  uvec4 v = uvec4(0xffffffffu);  // neutral for atomicMin
  if (i < pc.range.x) {
    const vec4 p = verts[pc.base.x + i];
    const vec3 q = p.xyz - pc.cam_pos.xyz;
    const float d = dot(q, pc.cam_forward.xyz);
    // a little slop for float rounding of the positions and of this projection
    const float r = p.w * 1.001 + 1e-6 * (abs(d) + length(q));
    const float dn = d - r, df = d + r;
    if (!(dn > 1e-6 * max(1.0, abs(d)))) {  // reaches the camera plane (or NaN): the whole frame
      v = uvec4(0u, 0u, ~(w - 1u), ~(h - 1u));
    } else {
      const vec3 ax = pc.cam_right.xyz / dot(pc.cam_right.xyz, pc.cam_right.xyz);
      const vec3 ay = pc.cam_up.xyz / dot(pc.cam_up.xyz, pc.cam_up.xyz);
      const float sx = dot(q, ax), sy = dot(q, ay), ex = r * length(ax), ey = r * length(ay);
      const float xlo = min((sx - ex) / dn, (sx - ex) / df), xhi = max((sx + ex) / dn, (sx + ex) / df);
      const float ylo = min((sy - ey) / dn, (sy - ey) / df), yhi = max((sy + ey) / dn, (sy + ey) / df);
      // NDC -> pixels as camera_direction: x = (ndc + 1) / 2 w, y = (1 - ndc) / 2 h (y down). Pixel k is traced
      // through k + 0.5; one pixel of margin on each side.
      const float fw = float(w), fh = float(h);
      const float x0 = clamp(floor((xlo + 1.0) * 0.5 * fw) - 1.0, 0.0, fw - 1.0);
      const float x1 = clamp(ceil((xhi + 1.0) * 0.5 * fw) + 1.0, 0.0, fw - 1.0);
      const float y0 = clamp(floor((1.0 - yhi) * 0.5 * fh) - 1.0, 0.0, fh - 1.0);
      const float y1 = clamp(ceil((1.0 - ylo) * 0.5 * fh) + 1.0, 0.0, fh - 1.0);
      v = uvec4(uint(x0), uint(y0), ~uint(x1), ~uint(y1));
    }
  }
  const uvec4 m = uvec4(subgroupMin(v.x), subgroupMin(v.y), subgroupMin(v.z), subgroupMin(v.w));
  if (subgroupElect()) {
    atomicMin(rect[0], m.x);
    atomicMin(rect[1], m.y);
    atomicMin(rect[2], m.z);
    atomicMin(rect[3], m.w);
  }
}
