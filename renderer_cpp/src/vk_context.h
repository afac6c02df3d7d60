// Vulkan instance, device selection and the few resource helpers the renderer needs (no window, no surface).
#pragma once
#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

#include "lss_ext.h"

namespace hl {

struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};

std::string vk_result_name(VkResult r);

#define VK_CHECK(expr)                                                                                   \
  do {                                                                                                   \
    VkResult hl_r_ = (expr);                                                                             \
    if (hl_r_ != VK_SUCCESS)                                                                             \
      throw ::hl::Error(std::string(#expr) + " failed: " + ::hl::vk_result_name(hl_r_) + " at " + __FILE__ + \
                        ":" + std::to_string(__LINE__));                                                 \
  } while (0)

// What a physical device can do, as `hairpt devices --json` reports it.
struct DeviceInfo {
  uint32_t index = 0;
  std::string name, driver_name, driver_info, type, backend;
  uint32_t api_version = 0, vendor_id = 0, device_id = 0, driver_id = 0;
  bool ray_tracing_pipeline = false;  // VK_KHR_ray_tracing_pipeline + acceleration_structure + features
  bool ray_query = false;
  bool native_lss = false;            // VK_NV_ray_tracing_linear_swept_spheres with linearSweptSpheres
  bool lss_extension = false;         // extension listed (feature may still be off)
  bool maintenance5 = false;
  uint64_t device_local_bytes = 0, host_visible_bytes = 0;
  uint32_t max_ray_hit_attribute_size = 0, max_ray_recursion_depth = 0;
  uint32_t shader_group_handle_size = 0, shader_group_base_alignment = 0, shader_group_handle_alignment = 0;
  uint32_t min_as_scratch_alignment = 0;
  float timestamp_period_ns = 1.f;
  bool timestamps = false;
  uint32_t max_compute_wg_count_x = 0;
  std::string reason;  // why it cannot trace rays, if it cannot
  bool can_trace() const { return ray_tracing_pipeline; }
};

struct Buffer {
  VkBuffer buffer = VK_NULL_HANDLE;
  VkDeviceMemory memory = VK_NULL_HANDLE;
  VkDeviceSize size = 0;
  VkDeviceAddress address = 0;
  void* mapped = nullptr;
};

enum class MemUse { Upload, GpuOnly, Readback };

class Context {
 public:
  Context();  // instance only
  ~Context();
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;

  const std::vector<DeviceInfo>& devices() const { return infos_; }
  // Picks native-LSS GPU > ray-tracing GPU > lavapipe (or `requested` when >= 0) and creates the device.
  void open_device(int requested, bool want_lss);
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

  uint64_t device_bytes_peak() const { return bytes_peak_; }
  uint64_t device_bytes_now() const { return bytes_now_; }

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
  PFN_vkSetDebugUtilsObjectNameEXT vkSetDebugUtilsObjectNameEXT = nullptr;

 private:
  void enumerate();
  uint32_t find_memory_type(uint32_t bits, VkMemoryPropertyFlags want, VkMemoryPropertyFlags fallback);
  std::vector<VkPhysicalDevice> physicals_;
  std::vector<DeviceInfo> infos_;
  uint32_t chosen_ = 0;
  bool lss_enabled_ = false;
  bool debug_utils_ = false;
  VkPhysicalDeviceMemoryProperties mem_props_{};
  uint64_t bytes_now_ = 0, bytes_peak_ = 0;
};

std::string devices_json(const std::vector<DeviceInfo>& infos, int chosen);

}  // namespace hl
