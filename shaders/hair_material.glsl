// hairlook: per-hit hair material parameters (lookdev controls). Library file: include-guarded, declares no
// bindings; the caller passes the strand index, the groom index and the strand parameter.
//
// hair_params_at(m, strand, groom, v) = hair_params_from(m) with
// * melanin (only when m.model.y has HAIR_FLAG_VARY_MELANIN, i.e. the material is melanin-based and has
//   melanin_randomize > 0 or tip_melanin): concentration c(v) = mix(root, tip, v) along the strand parameter
//   v (0 root, 1 tip); pigment amount m' = -ln(max(1 - c, 1e-4)) (the prepare.py convention) scaled by the
//   per-strand factor 1 + melanin_randomize (2 xi_0 - 1); sigma_a = eu (0.506, 0.841, 1.653) +
//   pheo (0.343, 0.733, 1.924) with eu = m' (1 - redness), pheo = m' redness; plus the tint's absorption;
// * roughness (whenever roughness_randomize > 0): beta_m and beta_n both scaled by the per-strand factor
//   1 + roughness_randomize (2 xi_1 - 1), clamped to [0.01, 1] (the schema's range).
// xi_k = hair_strand_random(strand, groom, k) is a hash of (groom, strand, k): the same for every hit, sample,
// frame and render seed, so a look is reproducible; hairlook.lookdev.strand_random mirrors it in Python.
#ifndef HAIRLOOK_HAIR_MATERIAL_GLSL
#define HAIRLOOK_HAIR_MATERIAL_GLSL

#include "host_device.h"
#include "sampling.glsl"
#include "bsdf_hair.glsl"

// Uniform in [0, 1) per (strand, groom, channel): three chained PCG permutations, 24 bits of the result.
float hair_strand_random(uint strand, uint groom, uint channel)
{
    uint h = pcg_hash(groom * 0x9E3779B9u + 0x632BE5ABu);
    h = pcg_hash(h ^ strand);
    h = pcg_hash(h ^ (channel * 0x85EBCA6Bu + 0x27D4EB2Fu));
    return float(h >> 8u) * (1.0 / 16777216.0);
}

// Absorption of a melanin concentration c in [0, 1) with pheomelanin fraction redness (prepare.py convention).
vec3 hair_sigma_a_from_melanin(float c, float redness, float pigment_scale)
{
    float m = -log(max(1.0 - c, 1e-4)) * pigment_scale;
    float eu = m * (1.0 - redness);
    float pheo = m * redness;
    return eu * vec3(0.506, 0.841, 1.653) + pheo * vec3(0.343, 0.733, 1.924);
}

HairParams hair_params_at(HairMaterialGpu m, uint strand, uint groom, float v)
{
    HairParams p = hair_params_from(m);
    if ((m.model.y & HAIR_FLAG_VARY_MELANIN) != 0u) {
        float c = mix(m.melanin.x, m.melanin.y, clamp(v, 0.0, 1.0));
        float scale = max(1.0 + m.lookdev.y * (2.0 * hair_strand_random(strand, groom, 0u) - 1.0), 0.0);
        p.sigma_a = hair_sigma_a_from_melanin(c, m.melanin.z, scale) + max(m.tint_sigma_a.xyz, vec3(0.0));
    }
    if (m.lookdev.z > 0.0) {
        float f = 1.0 + m.lookdev.z * (2.0 * hair_strand_random(strand, groom, 1u) - 1.0);
        p.beta_m = clamp(p.beta_m * f, 0.01, 1.0);
        p.beta_n = clamp(p.beta_n * f, 0.01, 1.0);
    }
    return p;
}

#endif  // HAIRLOOK_HAIR_MATERIAL_GLSL
