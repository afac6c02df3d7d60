// hairlook: runs the hair BSDF library (bsdf_hair.glsl, the code hair.rchit uses) on a buffer of queries so
// that tests can check eval / pdf / sampling of the shipped code on any Vulkan device (lavapipe included).
#version 460
#extension GL_EXT_scalar_block_layout : require
#extension GL_GOOGLE_include_directive : require

#include "host_device.h"
#include "bsdf_hair.glsl"
#include "hair_material.glsl"

layout(local_size_x = 64) in;

layout(set = 0, binding = B_BSDF_PROBE_IN, scalar) readonly buffer BsdfIn { BsdfProbeIn queries[]; };
layout(set = 0, binding = B_BSDF_PROBE_MATERIAL, scalar) readonly buffer BsdfMat { HairMaterialGpu materials[]; };
layout(set = 0, binding = B_BSDF_PROBE_OUT, scalar) writeonly buffer BsdfOut { BsdfProbeOut results[]; };
// count: total queries; base: index of the first query of this dispatch (large arrays go in chunks).
layout(push_constant) uniform Push { uint count; uint base; } pc;

void main()
{
    uint i = pc.base + gl_GlobalInvocationID.x;
    if (i >= pc.count) return;
    BsdfProbeIn q = queries[i];
    // mode.y selects the material (MATERIAL may hold several records; one record: always 0).
    uint mi = min(q.mode.y, uint(materials.length()) - 1u);
    // mode.z > 0: the per-strand lookdev parameters of strand mode.w of groom mode.z - 1 at strand parameter wi.w.
    HairParams p = (q.mode.z == 0u) ? hair_params_from(materials[mi])
                                    : hair_params_at(materials[mi], q.mode.w, q.mode.z - 1u, q.wi.w);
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
