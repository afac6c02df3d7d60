// Probes: run the shipped shader libraries (round_cone.glsl through lss_probe.comp, bsdf_hair.glsl through
// bsdf_probe.comp) on arrays of queries, so that tests check the code the renderer uses on any Vulkan device.
#pragma once
#include <string>
#include <vector>

#include "../../shaders/host_device.h"
#include "vk_context.h"

namespace hl {

// Runs the round-cone (emulated LSS) intersection on `rays`, with the end spheres or (end_caps_none) without.
std::vector<ProbeHit> probe_lss(Context& ctx, const std::vector<ProbeRay>& rays, const std::string& shader_dir,
                                bool end_caps_none = false);

// Runs bsdf_probe.comp on `queries`; query i uses materials[min(queries[i].mode.y, size - 1)] (usually a single
// material). Dispatches in chunks within maxComputeWorkGroupCount.
std::vector<BsdfProbeOut> probe_bsdf(Context& ctx, const std::vector<BsdfProbeIn>& queries,
                                     const std::vector<HairMaterialGpu>& materials, const std::string& shader_dir);

// Runs env_probe.comp on `queries` over a map's texels (with their conditional CDFs in w) and marginal CDF.
std::vector<EnvProbeOut> probe_env(Context& ctx, const std::vector<EnvProbeIn>& queries, const std::vector<vec4>& texels,
                                   const std::vector<float>& marginal, uint32_t w, uint32_t h, float rotation,
                                   const std::string& shader_dir);

}  // namespace hl
