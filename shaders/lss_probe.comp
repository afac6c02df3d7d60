// hairlook: runs round_cone_intersect / round_cone_normal (the code round_cone.rint uses) on a buffer of rays,
// so that tests can check the shipped intersection on any Vulkan device (lavapipe included).
#version 460
#extension GL_EXT_scalar_block_layout : require
#extension GL_GOOGLE_include_directive : require

#include "host_device.h"
#include "round_cone.glsl"

layout(local_size_x = 64) in;

layout(set = 0, binding = B_PROBE_IN, scalar) readonly buffer ProbeIn { ProbeRay rays[]; };
layout(set = 0, binding = B_PROBE_OUT, scalar) writeonly buffer ProbeOut { ProbeHit hits[]; };
layout(push_constant, scalar) uniform Push { ProbePush pc; };

void main()
{
    uint i = gl_GlobalInvocationID.x;
    if (i >= pc.count) return;
    const bool caps = (pc.flags & FLAG_END_CAPS_NONE) == 0u;
    ProbeRay r = rays[i];
    float t, u;
    ProbeHit o;
    o.result = vec4(0.0);
    o.normal = vec4(0.0);
    if (round_cone_intersect(r.origin.xyz, r.direction.xyz, r.origin.w, r.direction.w, r.p0, r.p1, caps, t, u)) {
        vec3 hit = r.origin.xyz + t * r.direction.xyz;
        o.result = vec4(t, u, 1.0, round_cone_u_at(hit, r.p0, r.p1));
        o.normal = vec4(round_cone_normal(hit, r.p0, r.p1, u), 0.0);
    }
    hits[i] = o;
}
