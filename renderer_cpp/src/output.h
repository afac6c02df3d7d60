// Writes render.exr (OpenImageIO, multi-layer channels) and metrics.json.
#pragma once
#include <string>

#include "renderer.h"

namespace hl {
void write_exr(const std::string& path, const Scene& scene, const RenderResult& r, const DeviceInfo& dev);
void write_metrics(const std::string& path, const Scene& scene, const RenderResult& r, const Context& ctx);
}  // namespace hl
