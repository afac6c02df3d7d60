// Vulkan instance, device selection and the few resource helpers the renderer needs (no window, no surface).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "errors.h"
#include "lss_ext.h"

// AMD's Vulkan Memory Allocator handles (declared as vk_mem_alloc.h does; only vk_context.cpp includes it).
typedef struct VmaAllocator_T* VmaAllocator;
typedef struct VmaAllocation_T* VmaAllocation;

namespace hl {

std::string vk_result_name(VkResult r);

// The kind of failure a VkResult means: device_lost, out_of_memory (out of host or device memory, a failed map,
// too many allocations), else `otherwise`.
ErrorKind vk_error_kind(VkResult r, ErrorKind otherwise = ErrorKind::Internal);

#define VK_CHECK_OR(expr, otherwise)                                                                      \
  do {                                                                                                   \
    VkResult hl_r_ = (expr);                                                                             \
    if (hl_r_ != VK_SUCCESS)                                                                             \
      throw ::hl::Error(std::string(#expr) + " failed: " + ::hl::vk_result_name(hl_r_) + " at " + __FILE__ + \
                            ":" + std::to_string(__LINE__),                                              \
                        ::hl::vk_error_kind(hl_r_, otherwise));                                          \
  } while (0)
#define VK_CHECK(expr) VK_CHECK_OR(expr, ::hl::ErrorKind::Internal)

// What a physical device can do, as `hairpt devices --json` reports it.
struct DeviceInfo {
  uint32_t index = 0;
  std::string name, driver_name, driver_info, type, backend;
  std::string uuid, driver_uuid;      // VkPhysicalDeviceIDProperties, lowercase 8-4-4-4-12 hex
  uint32_t api_version = 0, vendor_id = 0, device_id = 0, driver_id = 0;
  uint8_t pipeline_cache_uuid[VK_UUID_SIZE] = {};  // VkPhysicalDeviceProperties::pipelineCacheUUID
  bool ray_tracing_pipeline = false;  // VK_KHR_ray_tracing_pipeline + acceleration_structure + features
  bool ray_query = false;
  bool trace_rays_indirect = false;  // rayTracingPipelineTraceRaysIndirect (the wavefront loop's launches)
  bool native_lss = false;            // everything native LSS needs (below), with ray tracing: geometry.mode lss
  bool lss_extension = false;         // VK_NV_ray_tracing_linear_swept_spheres listed (features may still be off)
  bool lss_feature = false;           // ...RayTracingLinearSweptSpheresFeaturesNV::linearSweptSpheres
  bool maintenance5 = false;          // VK_KHR_maintenance5 listed and its maintenance5 feature on (Flags2 pipelines)
  bool lss_radius_format = false;     // R32_SFLOAT has ACCELERATION_STRUCTURE_RADIUS_BUFFER_BIT_NV (buffer features)
  bool lss_vertex_format = false;     // R32G32B32_SFLOAT has ACCELERATION_STRUCTURE_VERTEX_BUFFER_BIT_KHR
  std::string native_lss_reason;      // why native_lss is false (empty when true)
  uint64_t device_local_bytes = 0, host_visible_bytes = 0;
  uint32_t max_ray_hit_attribute_size = 0, max_ray_recursion_depth = 0;
  uint32_t shader_group_handle_size = 0, shader_group_base_alignment = 0, shader_group_handle_alignment = 0;
  uint32_t min_as_scratch_alignment = 0;
  float timestamp_period_ns = 1.f;
  bool timestamps = false;
  uint32_t max_compute_wg_count[3] = {0, 0, 0};
  uint32_t max_compute_wg_size[3] = {0, 0, 0};
  uint32_t max_storage_buffer_range = 0, max_image_dimension_2d = 0;
  uint64_t max_memory_allocation_size = 0;  // VkPhysicalDeviceMaintenance3Properties (0: not reported)
  uint32_t max_ray_dispatch_invocation_count = 0;  // VkPhysicalDeviceRayTracingPipelinePropertiesKHR (0: no RT)
  uint32_t min_storage_buffer_offset_alignment = 16;
  std::vector<std::string> lowered_limits;  // limits lowered for tests (HAIRPT_TEST_LIMIT_*), "name=value"
  std::string reason;  // why it cannot trace rays, if it cannot
  bool can_trace() const { return ray_tracing_pipeline; }
};

struct Buffer {
  VkBuffer buffer = VK_NULL_HANDLE;
  VmaAllocation allocation = nullptr;
  VkDeviceSize size = 0;
  VkDeviceAddress address = 0;
  void* mapped = nullptr;
  VkDeviceSize bytes = 0;      // the allocation's size (what the memory accounting counts)
  bool device_local = false;   // counted as device-local memory (else host-visible)
  VkBufferUsageFlags usage = 0;
};

// Where a buffer lives. GpuOnly: device-local memory the host never maps (scene buffers, acceleration structures,
// frame buffers), filled through staging copies (Uploader); Upload: host-visible, mapped, written by the host
// (per-batch uniforms, staging); Readback: host-visible and preferably host-cached, mapped, read by the host.
enum class MemUse { Upload, GpuOnly, Readback };

class Context {
 public:
  Context();  // instance only
  ~Context();
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;

  const std::vector<DeviceInfo>& devices() const { return infos_; }
  // The device a `--device` value names: an index or a device UUID (any case); throws no_device when none matches.
  // Empty: the best device that can trace (native-LSS GPU > ray-tracing GPU > lavapipe), -1 when none can.
  int find_device(const std::string& spec) const;
  // Creates the device `spec` names (find_device; empty: the best one), which must be able to trace rays.
  void open_device(const std::string& spec, bool want_lss);
  const DeviceInfo& info() const { return infos_[chosen_]; }
  bool lss_enabled() const { return lss_enabled_; }

  Buffer create_buffer(VkDeviceSize size, VkBufferUsageFlags usage, MemUse use, const char* name);
  void destroy(Buffer& b);
  void upload(Buffer& b, const void* data, VkDeviceSize size, VkDeviceSize offset = 0);
  // Copies `size` bytes from the start of `b` (mapped, or through a host-cached staging buffer).
  void download(const Buffer& b, void* data, VkDeviceSize size);
  void name_object(uint64_t handle, VkObjectType type, const char* name);

  VkCommandBuffer begin_commands();
  void submit_and_wait(VkCommandBuffer cmd);  // frees the command buffer

  // Buffer bytes at their peak and now: all buffers, device-local ones (GpuOnly buffers placed in DEVICE_LOCAL
  // memory) and host-visible ones (Upload / Readback: staging, readback, uniforms; and GpuOnly buffers a device
  // placed outside device-local memory). Allocation sizes, not the larger memory blocks VMA carves them from.
  uint64_t bytes_peak() const { return bytes_peak_; }
  uint64_t bytes_now() const { return bytes_now_; }
  uint64_t device_bytes_peak() const { return device_peak_; }
  uint64_t host_visible_bytes_peak() const { return host_peak_; }
  uint64_t device_bytes_now() const { return device_now_; }
  uint64_t host_visible_bytes_now() const { return host_now_; }
  // Host-visible transfer buffers (upload staging, readback): a warm renderer keeps one of each usage between
  // transfers (`keep_host_buffers`), since allocating and first touching them costs more than the copies;
  // otherwise they are freed when released. `host_buffer` returns a kept one of that usage that is large enough, or
  // a new one.
  bool keep_host_buffers = false;
  Buffer host_buffer(VkDeviceSize size, VkBufferUsageFlags usage, MemUse use, const char* name);
  void release_host_buffer(Buffer& b);
  // The peaks start again from what is allocated now (a warm renderer reports each render's own peak).
  void reset_peaks() { bytes_peak_ = bytes_now_, device_peak_ = device_now_, host_peak_ = host_now_; }

  // Pipeline cache (hairpt render --pipeline-cache PATH): loads PATH when it holds a cache of this device (its
  // header checked against vendorID, deviceID and pipelineCacheUUID; anything else: one warning on stderr and an
  // empty cache). PATH an existing directory: the file in it named after the device UUID (pipeline_cache_file).
  // Empty: no cache. Call after open_device.
  void open_pipeline_cache(const std::string& path);
  // Writes the cache back (a temporary file in the same folder, then a rename) when its data differs from what was
  // loaded; a failure is a warning. Call once the pipelines exist.
  void save_pipeline_cache();
  VkPipelineCache pipeline_cache = VK_NULL_HANDLE;  // VK_NULL_HANDLE: none
  std::string pipeline_cache_path;    // the file (empty: off)
  std::string pipeline_cache_status = "off";  // off, miss (no usable file: created), hit (a matching file loaded)
  std::string pipeline_cache_warning;  // why a file was not used ("" when it was, or there was none)
  uint64_t pipeline_cache_loaded_bytes = 0, pipeline_cache_saved_bytes = 0;
  bool pipeline_cache_written = false;
  int pipeline_cache_driver_hit = -1;  // the ray-tracing pipeline's creation feedback: 1 found in the cache, 0 not,
                                       // -1 no feedback (no cache, or the driver gave none)
  double compute_pipeline_ms = 0;  // wall time of vkCreateComputePipelines calls (ComputeKernel)
  VmaAllocator allocator = nullptr;

  VkInstance instance = VK_NULL_HANDLE;
  VkPhysicalDevice physical = VK_NULL_HANDLE;
  VkDevice device = VK_NULL_HANDLE;
  VkQueue queue = VK_NULL_HANDLE;
  uint32_t queue_family = 0;
  VkCommandPool pool = VK_NULL_HANDLE;

  // Extension entry points.
  PFN_vkCreateAccelerationStructureKHR vkCreateAccelerationStructureKHR = nullptr;
  PFN_vkDestroyAccelerationStructureKHR vkDestroyAccelerationStructureKHR = nullptr;
  PFN_vkGetAccelerationStructureBuildSizesKHR vkGetAccelerationStructureBuildSizesKHR = nullptr;
  PFN_vkCmdBuildAccelerationStructuresKHR vkCmdBuildAccelerationStructuresKHR = nullptr;
  PFN_vkCmdWriteAccelerationStructuresPropertiesKHR vkCmdWriteAccelerationStructuresPropertiesKHR = nullptr;
  PFN_vkCmdCopyAccelerationStructureKHR vkCmdCopyAccelerationStructureKHR = nullptr;
  PFN_vkGetAccelerationStructureDeviceAddressKHR vkGetAccelerationStructureDeviceAddressKHR = nullptr;
  PFN_vkCreateRayTracingPipelinesKHR vkCreateRayTracingPipelinesKHR = nullptr;
  PFN_vkGetRayTracingShaderGroupHandlesKHR vkGetRayTracingShaderGroupHandlesKHR = nullptr;
  PFN_vkCmdTraceRaysKHR vkCmdTraceRaysKHR = nullptr;
  PFN_vkCmdTraceRaysIndirectKHR vkCmdTraceRaysIndirectKHR = nullptr;
  PFN_vkSetDebugUtilsObjectNameEXT vkSetDebugUtilsObjectNameEXT = nullptr;

 private:
  void enumerate();
  std::vector<VkPhysicalDevice> physicals_;
  std::vector<DeviceInfo> infos_;
  uint32_t chosen_ = 0;
  bool lss_enabled_ = false;
  bool debug_utils_ = false;
  VkPhysicalDeviceMemoryProperties mem_props_{};
  uint64_t bytes_now_ = 0, bytes_peak_ = 0;
  uint64_t device_now_ = 0, device_peak_ = 0, host_now_ = 0, host_peak_ = 0;
  std::vector<uint8_t> pipeline_cache_loaded_;
  struct KeptBuffer {
    Buffer buffer;
    VkBufferUsageFlags usage = 0;
  };
  std::vector<KeptBuffer> kept_host_;
};

// Batched uploads into buffers: a mapped destination is written directly; any other gets a copy from a
// host-visible staging buffer, recorded into one command buffer. Staging is bounded by `budget` bytes: when the
// next copy does not fit, what is recorded is submitted and waited for and the staging buffer is reused; flush()
// submits the rest (copies not flushed when the Uploader is destroyed, as when an error unwinds, are dropped).
// Uploads of one Uploader are visible to every command submitted after its flush.
class Uploader {
 public:
  // `expected`: the bytes the caller means to upload (0: unknown), so that one staging buffer of that size (at most
  // the budget) serves them all.
  explicit Uploader(Context& ctx, VkDeviceSize expected = 0, VkDeviceSize budget = VkDeviceSize(64) << 20);
  ~Uploader();
  Uploader(const Uploader&) = delete;
  Uploader& operator=(const Uploader&) = delete;
  void upload(Buffer& dst, const void* data, VkDeviceSize size, VkDeviceSize offset = 0);
  void flush();
  uint32_t submits() const { return submits_; }

 private:
  Context& ctx_;
  VkDeviceSize expected_, budget_;
  Buffer staging_;
  VkDeviceSize used_ = 0;
  VkCommandBuffer cmd_ = VK_NULL_HANDLE;
  uint32_t submits_ = 0;
};

// The pipeline-cache file for a device in folder `dir`: hairpt-<device uuid>.vkpipelinecache (vendor and device id
// where the device has no UUID).
std::string pipeline_cache_file(const std::string& dir, const DeviceInfo& d);

// Whether `spec` has the shape of a `--device` value: a decimal index or a UUID (8-4-4-4-12 hex digits, any case).
bool is_device_spec(const std::string& spec);
// Checks a `--device` value: a UUID, or a decimal index below 2^31 (any number of digits; no sign, space or
// prefix). Throws UsageError naming the value otherwise (an index too large to be one is not wrapped around).
void check_device_spec(const std::string& spec);

// `hairpt devices --json`: {"version": 1, "selected": index or null, "devices": [...]} (docs/RENDERER.md).
std::string devices_json(const std::vector<DeviceInfo>& infos, int chosen);

}  // namespace hl
