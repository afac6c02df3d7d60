// The render: device buffers, the ray-tracing pipeline and SBT, the passes, and the results they read back.
#pragma once
#include <atomic>
#include <functional>
#include <memory>
#include <map>
#include <string>
#include <vector>

#include "accel.h"
#include "scene.h"
#include "vk_context.h"

namespace hl {

struct RenderResult {
  uint32_t width = 0, height = 0, spp = 0;
  std::vector<vec4> beauty;       // rgb, alpha (averaged)
  std::vector<AovAccum> aov;      // averaged: albedo rgb + roughness, specular albedo rgb + first-hit fraction
  std::vector<Visibility> vis;
  std::vector<uint32_t> sample_count;         // samples each pixel took (the sample_count AOV; empty unless asked)
  std::map<std::string, double> timings_ms;   // GPU timestamps per pass, plus wall-clock figures
  std::map<std::string, double> memory_bytes;
  std::map<std::string, double> counts;
  std::vector<std::string> skipped;           // passes or resources the scene did not need
  std::vector<int64_t> hair_rect;             // hair_primary's screen rectangle x0, y0, x1, y1 (inclusive); empty: none
  struct Saving {
    std::string what;
    double bytes;  // memory not allocated
    double ms;     // time not spent, where measurable (-1: not measurable without running it)
  };
  std::vector<Saving> savings;
  std::string geometry_mode;                  // resolved mode
  std::string path_loop;                      // "megakernel" or "wavefront" (render.path_loop, HAIRPT_PATH_LOOP)
  float rgb_max = 0.f;                        // largest |R|, |G|, |B| of the beauty (picks the EXR's rgb format)
  uint32_t frame_rows_per_tile = 0;           // the frame was traced in tiles of this many rows (limits.h)
  std::string frame_tiles_limited_by;         // the device limit that made it more than one tile ("" when one)
  std::vector<double> batch_ms;               // GPU time of each path-tracing batch
  nlohmann::json cache = nlohmann::json::object();  // what was reused: geometry / blas hit or miss, bytes (metrics)
};

using ProgressFn = std::function<void(uint32_t batch, uint32_t batches, uint32_t samples, double elapsed_s)>;

// Progressive previews (hairpt render --preview PATH, serve's "preview"): after a batch, at most every
// interval_ms, the frame so far (each pixel's mean over its samples, RGBA float32, little-endian, rows top to
// bottom, width x height) is written to `path` (a temporary name, then renamed: a reader never sees half a file),
// then `written` is called with the samples it holds (the most any pixel took) and the batch. The last batch writes
// none (the result follows). Frames above kPreviewMaxPixels write none.
struct PreviewRequest {
  std::string path;
  double interval_ms = 250.0;
  std::function<void(const std::string& path, uint32_t samples, uint32_t batch)> written;
};
inline constexpr size_t kPreviewMaxPixels = size_t(1) << 22;

// Loads a lat-long map as a render does (checks: a regular image file within one binding, finite texels >= 0);
// rgb in xyz, w 0 (build_env_distribution fills it).
std::vector<vec4> load_latlong_map(const std::string& path, const DeviceInfo& dev, uint32_t& w, uint32_t& h);

// Resolves geometry.mode ("auto" -> "lss" when native, else "lss_emulated"); throws when "lss" is not native.
std::string resolve_geometry_mode(const std::string& requested, const Context& ctx);

// Resolves render.path_loop ("auto" -> "wavefront" on a CPU device and for lss_emulated on a GPU, else "megakernel";
// the resolved geometry mode decides); throws when "wavefront" lacks indirect trace launches.
std::string resolve_path_loop(const std::string& requested, const Context& ctx, const std::string& geometry_mode);

// A device's renderer, for one render (hairpt render) or many (hairpt serve): it keeps the ray-tracing pipeline,
// the frame's compute kernels and, within `scene_cache_bytes`, the geometry of recent scenes (device buffers, BLAS
// and TLAS under the scene's geometry_key and resolved mode, least recently used evicted first) between renders.
// A cached scene's render uploads only its shading tables (materials, mesh albedo, lights); the image is the same
// bit for bit. Every resource a render allocates for its frame is freed when it returns or throws.
class Renderer {
 public:
  Renderer(Context& ctx, std::string shader_dir, uint64_t scene_cache_bytes);
  ~Renderer();
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;
  // The stages, in order: plan the frame (limits.h), acquire the scene's geometry (cache, or upload, skinning,
  // BLAS, compaction, TLAS), frame buffers, pipeline (kept), warm-up (once per loop and mode), visibility passes,
  // path tracing in batches, read back. `cancel` is checked between stages and batches (CancelledError).
  RenderResult render(const Scene& scene, const ProgressFn& progress, const std::atomic<bool>* cancel = nullptr,
                      const PreviewRequest* preview = nullptr);
  // Renders a tiny built-in scene in every geometry mode and path loop the device has, so that the pipelines are
  // created and compiled before the first job; returns what each took.
  nlohmann::json warm_up();
  nlohmann::json cache_json() const;  // entries, bytes, budget, hits, misses, evictions
  void clear_cache();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// One render with a fresh Renderer and no scene cache (hairpt render).
RenderResult render(Context& ctx, const Scene& scene, const std::string& shader_dir, const ProgressFn& progress,
                    const PreviewRequest* preview = nullptr);

}  // namespace hl
