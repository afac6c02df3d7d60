// hairlook: runs the environment's importance sampling (envmap.glsl, the code the path tracer uses) on a buffer
// of queries, so that tests can check its distribution (chi-square), its density and the lookup on any device.
#version 460
#extension GL_EXT_scalar_block_layout : require
#extension GL_GOOGLE_include_directive : require

#include "host_device.h"
#include "sampling.glsl"

layout(local_size_x = 64) in;

layout(set = 0, binding = B_ENV_PROBE_IN, scalar) readonly buffer EnvIn { EnvProbeIn queries[]; };
layout(set = 0, binding = B_ENV_PROBE_TEXELS, std430) readonly buffer EnvTexels { vec4 env_texels[]; };
layout(set = 0, binding = B_ENV_PROBE_MARGINAL, std430) readonly buffer EnvMarginal { float env_marginal[]; };
layout(set = 0, binding = B_ENV_PROBE_OUT, scalar) writeonly buffer EnvOut { EnvProbeOut results[]; };
layout(push_constant, scalar) uniform Push { EnvProbePush pc; };

#include "envmap.glsl"

void main()
{
    const uint i = pc.size.w + gl_GlobalInvocationID.x;
    if (i >= pc.size.x) return;
    const EnvProbeIn q = queries[i];
    const uint w = pc.size.y, h = pc.size.z;
    const float rot = pc.params.x;
    EnvProbeOut o;
    vec3 dir;
    float pdf;
    if (q.mode.x == 0u) {
        dir = env_sample(q.q.xy, w, h, rot, pdf);
    } else {
        dir = normalize(q.q.xyz);
        pdf = env_pdf(dir, w, h, rot);
    }
    o.dir_pdf = vec4(dir, pdf);
    o.radiance_pdf = vec4(env_lookup(dir, w, h, rot), env_pdf(dir, w, h, rot));
    results[i] = o;
}
