// Writes render.exr (OpenImageIO, multi-layer channels) and metrics.json.
#pragma once
#include <string>

#include "renderer.h"

namespace hl {

// The EXR's R, G, B are half floats unless a value exceeds the half range (65504): then float32, so that
// radiance is never written as infinity. A is half; hairlook:rgb_format says which.
constexpr float kHalfMax = 65504.f;
const char* rgb_format(const RenderResult& r);

void write_exr(const std::string& path, const Scene& scene, const RenderResult& r, const DeviceInfo& dev);
void write_metrics(const std::string& path, const Scene& scene, const RenderResult& r, const Context& ctx);

// Writes DIR/render.exr and DIR/metrics.json so that neither ever exists half-written under its final name: each is
// written to a temporary name in DIR, flushed to disk, and renamed into place, the EXR first and metrics.json last
// (a reader that sees metrics.json sees the whole EXR). A failure removes the temporary files and throws.
struct Outputs {
  std::string exr, metrics;
};
Outputs write_outputs(const std::string& dir, const Scene& scene, const RenderResult& r, const Context& ctx);

}  // namespace hl
