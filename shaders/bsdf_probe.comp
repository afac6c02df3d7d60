// hairlook: runs the hair BSDF library (bsdf_hair.glsl, the code hair.rchit uses) on a buffer of queries so
// that tests can check eval / pdf / sampling of the shipped code on any Vulkan device (lavapipe included).
#version 460
#extension GL_EXT_scalar_block_layout : require
#extension GL_GOOGLE_include_directive : require

#include "host_device.h"
#include "bsdf_hair.glsl"

// Proposed for host_device.h (to be moved there; the guard lets this file keep compiling afterwards).
#ifndef HL_HAS_BSDF_PROBE
struct BsdfProbeIn {
    vec4 wo_h;         // wo xyz (local hair frame, unit), w = h in [-1, 1]
    vec4 wi;           // wi xyz (mode 0), w unused
    vec4 u;            // four uniforms in [0, 1) (mode 1)
    uvec4 mode;        // x: 0 = eval + pdf of the given wi, 1 = sample; yzw unused
};
struct BsdfProbeOut {
    vec4 f_pdf;        // f(wo, wi) rgb (no cosine), pdf (solid angle); mode 1: of the sampled wi, pdf as returned
    vec4 wi_valid;     // wi xyz (given or sampled), w = 1 if valid (mode 1: hair_sample returned true)
    vec4 weight_pdf;   // f |cos theta_i| / pdf rgb; w = hair_pdf(wo, wi) re-evaluated (mode 1 consistency check)
    vec4 albedo;       // hair_albedo_approx rgb, w = hair_specular_albedo_approx().x
};
#endif
#define B_BSDF_PROBE_IN       0
#define B_BSDF_PROBE_MATERIAL 1
#define B_BSDF_PROBE_OUT      2

layout(local_size_x = 64) in;

layout(set = 0, binding = B_BSDF_PROBE_IN, scalar) readonly buffer BsdfIn { BsdfProbeIn queries[]; };
layout(set = 0, binding = B_BSDF_PROBE_MATERIAL, scalar) readonly buffer BsdfMat { HairMaterialGpu material; };
layout(set = 0, binding = B_BSDF_PROBE_OUT, scalar) writeonly buffer BsdfOut { BsdfProbeOut results[]; };
layout(push_constant) uniform Push { uint count; } pc;

void main()
{
    uint i = gl_GlobalInvocationID.x;
    if (i >= pc.count) return;
    BsdfProbeIn q = queries[i];
    HairParams p = hair_params_from(material);
    vec3 wo = q.wo_h.xyz;
    float h = q.wo_h.w;

    BsdfProbeOut o;
    o.albedo = vec4(hair_albedo_approx(p), hair_specular_albedo_approx(p).x);
    if (q.mode.x == 1u) {
        vec3 wi, weight;
        float pdf;
        bool ok = hair_sample(p, wo, h, q.u, wi, weight, pdf);
        o.f_pdf = vec4(ok ? hair_eval(p, wo, wi, h) : vec3(0.0), pdf);
        o.wi_valid = vec4(wi, ok ? 1.0 : 0.0);
        o.weight_pdf = vec4(weight, ok ? hair_pdf(p, wo, wi, h) : 0.0);
    } else {
        vec3 wi = q.wi.xyz;
        vec3 f = hair_eval(p, wo, wi, h);
        float pdf = hair_pdf(p, wo, wi, h);
        float cos_i = safe_sqrt(1.0 - wi.x * wi.x);
        o.f_pdf = vec4(f, pdf);
        o.wi_valid = vec4(wi, 1.0);
        o.weight_pdf = vec4(pdf > 0.0 ? f * cos_i / pdf : vec3(0.0), 0.0);
    }
    results[i] = o;
}
