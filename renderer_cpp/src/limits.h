// What a render needs from the device, worked out before anything is allocated (docs/RENDERER.md, "Device
// limits"): every storage-buffer binding against maxStorageBufferRange, every allocation against
// maxMemoryAllocationSize, every trace against maxRayDispatchInvocationCount and the launch-size limits, and the
// memory the frame takes against what the device and the host have. What can be split is split (the frame into
// tiles of rows, the hair build-input passes into chunks); what cannot is refused with the limit, the need and
// the device named.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "vk_context.h"

namespace hl {

// "152.6 MiB (160000000 bytes)"
std::string format_bytes(uint64_t bytes);

// The largest binding a storage buffer may have on `dev`: min(maxStorageBufferRange, maxMemoryAllocationSize).
uint64_t max_binding_bytes(const DeviceInfo& dev);

// bad_scene unless `bytes` fit one storage-buffer binding and one allocation of `dev`. `what` names the array
// ("hair vertices (10000000 x 16 B)"), `hint` what the user can do about it.
void require_binding(const std::string& what, uint64_t bytes, const DeviceInfo& dev, const std::string& hint);
// bad_scene unless `bytes` fit one allocation of `dev` (buffers reached by device address, not bound).
void require_allocation(const std::string& what, uint64_t bytes, const DeviceInfo& dev, const std::string& hint);

// A band of rows of the frame, traced and stored on its own (its own per-pixel buffers and descriptor set).
struct FrameTile {
  uint32_t y0 = 0, rows = 0;
};

struct PerPixelBuffer {
  std::string name;      // "accumulation", "first-hit AOV", "visibility"
  uint32_t bytes = 0;    // per pixel
};

struct FramePlan {
  std::vector<FrameTile> tiles;
  uint32_t rows_per_tile = 0;
  std::string limited_by;          // the limit that set rows_per_tile ("" when the frame is one tile)
  uint64_t device_bytes = 0;       // per-pixel buffers of all tiles
  uint64_t host_bytes = 0;         // the frame read back (beauty and the AOVs asked for)
};

// Splits a width x height frame into tiles of rows such that each tile's per-pixel buffers fit one binding and
// one allocation and each trace fits the dispatch limits; refuses (bad_scene) a frame not even one row of which
// fits. A frame that fits is one tile (traced exactly as before tiling existed).
FramePlan plan_frame(uint32_t width, uint32_t height, const std::vector<PerPixelBuffer>& buffers,
                     const std::vector<PerPixelBuffer>& host_arrays, const DeviceInfo& dev);

// out_of_memory, before allocating, when the frame (plus `other_device_bytes` of scene data) cannot fit the
// device's memory or the host's available memory (a CPU device's memory is host memory).
void check_frame_memory(uint32_t width, uint32_t height, const FramePlan& plan, uint64_t other_device_bytes,
                        const DeviceInfo& dev);

}  // namespace hl
