#include "limits.h"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

namespace hl {

std::string format_bytes(uint64_t bytes) {
  char buf[96];
  const double b = double(bytes);
  if (b >= 1024.0 * 1024 * 1024)
    std::snprintf(buf, sizeof buf, "%.2f GiB (%llu bytes)", b / (1024.0 * 1024 * 1024), (unsigned long long)bytes);
  else if (b >= 1024.0 * 1024)
    std::snprintf(buf, sizeof buf, "%.1f MiB (%llu bytes)", b / (1024.0 * 1024), (unsigned long long)bytes);
  else
    std::snprintf(buf, sizeof buf, "%llu bytes", (unsigned long long)bytes);
  return buf;
}

static std::string device_label(const DeviceInfo& dev) { return "device " + std::to_string(dev.index) + " '" + dev.name + "'"; }

uint64_t max_binding_bytes(const DeviceInfo& dev) {
  uint64_t m = dev.max_storage_buffer_range;
  if (dev.max_memory_allocation_size) m = std::min<uint64_t>(m, dev.max_memory_allocation_size);
  return m;
}

void require_allocation(const std::string& what, uint64_t bytes, const DeviceInfo& dev, const std::string& hint) {
  if (dev.max_memory_allocation_size && bytes > dev.max_memory_allocation_size)
    throw SceneError("the scene needs " + format_bytes(bytes) + " in one allocation for " + what + "; " +
                     device_label(dev) + " allows " + format_bytes(dev.max_memory_allocation_size) +
                     " per allocation (maxMemoryAllocationSize)" + (hint.empty() ? "" : ": " + hint));
}

void require_binding(const std::string& what, uint64_t bytes, const DeviceInfo& dev, const std::string& hint) {
  if (bytes > dev.max_storage_buffer_range)
    throw SceneError("the scene needs " + format_bytes(bytes) + " in one storage-buffer binding for " + what + "; " +
                     device_label(dev) + " allows " + format_bytes(dev.max_storage_buffer_range) +
                     " per binding (maxStorageBufferRange)" + (hint.empty() ? "" : ": " + hint));
  require_allocation(what, bytes, dev, hint);
}

FramePlan plan_frame(uint32_t width, uint32_t height, const std::vector<PerPixelBuffer>& buffers,
                     const std::vector<PerPixelBuffer>& host_arrays, const DeviceInfo& dev) {
  const std::string frame = "frame " + std::to_string(width) + "x" + std::to_string(height);
  uint64_t rows = height;
  std::string by;
  auto limit_rows = [&](uint64_t r, const std::string& why) {
    if (r < rows) rows = r, by = why;
  };
  // launch size: width <= maxComputeWorkGroupCount[0] x maxComputeWorkGroupSize[0] (and the same for height)
  const uint64_t max_w = uint64_t(dev.max_compute_wg_count[0]) * dev.max_compute_wg_size[0];
  const uint64_t max_h = uint64_t(dev.max_compute_wg_count[1]) * dev.max_compute_wg_size[1];
  if (max_w && width > max_w)
    throw SceneError(frame + ": a trace of " + std::to_string(width) + " pixels per row exceeds what " + device_label(dev) +
                     " launches (maxComputeWorkGroupCount[0] x maxComputeWorkGroupSize[0] = " + std::to_string(max_w) + ")");
  if (max_h) limit_rows(max_h, "maxComputeWorkGroupCount[1] x maxComputeWorkGroupSize[1] = " + std::to_string(max_h) + " rows per trace");
  if (dev.max_ray_dispatch_invocation_count) {
    const uint64_t r = dev.max_ray_dispatch_invocation_count / width;
    if (r == 0)
      throw SceneError(frame + ": one row of " + std::to_string(width) + " rays exceeds " + device_label(dev) +
                       "'s maxRayDispatchInvocationCount " + std::to_string(dev.max_ray_dispatch_invocation_count));
    limit_rows(r, "maxRayDispatchInvocationCount " + std::to_string(dev.max_ray_dispatch_invocation_count) + " rays per trace");
  }
  const uint64_t bind = max_binding_bytes(dev);
  const bool alloc_smaller = dev.max_memory_allocation_size && dev.max_memory_allocation_size < dev.max_storage_buffer_range;
  const std::string bind_name = alloc_smaller ? "maxMemoryAllocationSize " + format_bytes(bind)
                                              : "maxStorageBufferRange " + format_bytes(bind);
  uint64_t dev_per_pixel = 0, host_per_pixel = 0;
  for (const PerPixelBuffer& b : buffers) {
    dev_per_pixel += b.bytes;
    const uint64_t row = uint64_t(width) * b.bytes;
    if (row > bind)
      throw SceneError(frame + ": one row of its " + b.name + " buffer (" + std::to_string(b.bytes) + " B per pixel) needs " +
                       format_bytes(row) + "; " + device_label(dev) + " allows " + bind_name + " per buffer");
    limit_rows(bind / row, bind_name + " per " + b.name + " buffer (" + std::to_string(b.bytes) + " B per pixel)");
  }
  for (const PerPixelBuffer& b : host_arrays) host_per_pixel += b.bytes;
  FramePlan plan;
  const uint32_t n = static_cast<uint32_t>((uint64_t(height) + rows - 1) / rows);
  plan.rows_per_tile = static_cast<uint32_t>((uint64_t(height) + n - 1) / n);  // n tiles, the last may be shorter
  for (uint32_t y = 0; y < height; y += plan.rows_per_tile)
    plan.tiles.push_back({y, std::min(plan.rows_per_tile, height - y)});
  if (plan.tiles.size() > 1) plan.limited_by = by;
  const uint64_t npix = uint64_t(width) * height;
  plan.device_bytes = npix * dev_per_pixel;
  plan.host_bytes = npix * host_per_pixel;
  return plan;
}

// Bytes the host can still give this process: MemAvailable, and the cgroup (v2) limit when one is set. 0: unknown.
static uint64_t host_available_bytes() {
  uint64_t avail = 0;
  std::ifstream mi("/proc/meminfo");
  std::string key;
  uint64_t kb = 0;
  std::string unit;
  while (mi >> key >> kb) {
    std::getline(mi, unit);
    if (key == "MemAvailable:") {
      avail = kb * 1024;
      break;
    }
  }
  std::ifstream mx("/sys/fs/cgroup/memory.max"), cur("/sys/fs/cgroup/memory.current");
  std::string max_s;
  uint64_t used = 0;
  if (mx >> max_s && max_s != "max" && cur >> used) {
    try {
      const uint64_t lim = std::stoull(max_s);
      const uint64_t left = lim > used ? lim - used : 0;
      avail = avail ? std::min(avail, left) : left;
    } catch (...) {
    }
  }
  // tests: HAIRPT_TEST_LIMIT_HOST_MEMORY=BYTES lowers it (as HAIRPT_TEST_LIMIT_* lower the device limits)
  if (const char* v = std::getenv("HAIRPT_TEST_LIMIT_HOST_MEMORY"); v && *v) {
    char* end = nullptr;
    const unsigned long long x = std::strtoull(v, &end, 10);
    if (*end || x == 0) throw UsageError(std::string("HAIRPT_TEST_LIMIT_HOST_MEMORY must be a positive integer (got '") + v + "')");
    avail = avail ? std::min<uint64_t>(avail, x) : x;
  }
  return avail;
}

void check_frame_memory(uint32_t width, uint32_t height, const FramePlan& plan, uint64_t other_device_bytes,
                        const DeviceInfo& dev) {
  const std::string frame = "frame " + std::to_string(width) + "x" + std::to_string(height);
  const bool cpu = dev.type == "cpu";  // lavapipe: device memory is host memory
  const uint64_t dev_need = plan.device_bytes + other_device_bytes;
  if (!cpu && dev.device_local_bytes && dev_need > dev.device_local_bytes)
    throw OutOfMemoryError(frame + " needs " + format_bytes(plan.device_bytes) + " of per-pixel device buffers (plus " +
                           format_bytes(other_device_bytes) + " of scene data); " + device_label(dev) + " has " +
                           format_bytes(dev.device_local_bytes) + " of device-local memory: render fewer pixels or fewer AOVs");
  const uint64_t host_need = plan.host_bytes + (cpu ? dev_need : 0);
  const uint64_t avail = host_available_bytes();
  if (avail && host_need > avail)
    throw OutOfMemoryError(frame + " needs " + format_bytes(host_need) + " of host memory (" + format_bytes(plan.host_bytes) +
                           " for the frame read back" +
                           (cpu ? ", " + format_bytes(dev_need) + " for the per-pixel buffers and scene data of " +
                                      device_label(dev) + ", whose memory is host memory"
                                : std::string()) +
                           "); " + format_bytes(avail) + " is available (MemAvailable / cgroup memory.max): render fewer "
                           "pixels or fewer AOVs");
}

}  // namespace hl
