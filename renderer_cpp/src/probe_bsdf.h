// BSDF probe: runs the shipped hair BSDF library (bsdf_hair.glsl through bsdf_probe.comp) on arrays of queries.
#pragma once
#include <string>
#include <vector>

#include "vk_context.h"

namespace hl {
#include "../../shaders/host_device.h"
}
