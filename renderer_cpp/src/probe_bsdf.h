// BSDF probe: runs the shipped hair BSDF library (bsdf_hair.glsl, through bsdf_probe.comp) on arrays of queries,
// so that tests can check eval / pdf / sampling of the code hair.rchit uses on any Vulkan device.
#pragma once
#include <string>
#include <vector>

#include "../../shaders/host_device.h"
#include "vk_context.h"

namespace hl {

// Runs bsdf_probe.comp on `queries`; query i uses materials[min(queries[i].mode.y, size - 1)] (usually a single
// material). Dispatches in chunks within maxComputeWorkGroupCount.
std::vector<BsdfProbeOut> probe_bsdf(Context& ctx, const std::vector<BsdfProbeIn>& queries,
                                     const std::vector<HairMaterialGpu>& materials, const std::string& shader_dir);

}  // namespace hl
