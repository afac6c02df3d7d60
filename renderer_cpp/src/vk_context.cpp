#include "vk_context.h"

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <type_traits>
#include <unistd.h>
#include <vk_mem_alloc.h>

namespace hl {

std::string vk_result_name(VkResult r) {
  switch (r) {
#define HL_CASE(x) \
  case x:          \
    return #x;
    HL_CASE(VK_SUCCESS)
    HL_CASE(VK_NOT_READY)
    HL_CASE(VK_TIMEOUT)
    HL_CASE(VK_INCOMPLETE)
    HL_CASE(VK_ERROR_OUT_OF_HOST_MEMORY)
    HL_CASE(VK_ERROR_OUT_OF_DEVICE_MEMORY)
    HL_CASE(VK_ERROR_INITIALIZATION_FAILED)
    HL_CASE(VK_ERROR_DEVICE_LOST)
    HL_CASE(VK_ERROR_MEMORY_MAP_FAILED)
    HL_CASE(VK_ERROR_LAYER_NOT_PRESENT)
    HL_CASE(VK_ERROR_EXTENSION_NOT_PRESENT)
    HL_CASE(VK_ERROR_FEATURE_NOT_PRESENT)
    HL_CASE(VK_ERROR_INCOMPATIBLE_DRIVER)
    HL_CASE(VK_ERROR_TOO_MANY_OBJECTS)
    HL_CASE(VK_ERROR_FORMAT_NOT_SUPPORTED)
    HL_CASE(VK_ERROR_FRAGMENTED_POOL)
    HL_CASE(VK_ERROR_OUT_OF_POOL_MEMORY)
    HL_CASE(VK_ERROR_INVALID_EXTERNAL_HANDLE)
    HL_CASE(VK_ERROR_FRAGMENTATION)
    HL_CASE(VK_ERROR_INVALID_OPAQUE_CAPTURE_ADDRESS)
    HL_CASE(VK_ERROR_UNKNOWN)
#undef HL_CASE
    default:
      return "VkResult(" + std::to_string(static_cast<int>(r)) + ")";
  }
}

ErrorKind vk_error_kind(VkResult r, ErrorKind otherwise) {
  switch (r) {
    case VK_ERROR_DEVICE_LOST:
      return ErrorKind::DeviceLost;
    case VK_ERROR_OUT_OF_HOST_MEMORY:
    case VK_ERROR_OUT_OF_DEVICE_MEMORY:
    case VK_ERROR_MEMORY_MAP_FAILED:
    case VK_ERROR_TOO_MANY_OBJECTS:
      return ErrorKind::OutOfMemory;
    default:
      return otherwise;
  }
}

// Lowercase 8-4-4-4-12 hex of a 16-byte UUID.
static std::string uuid_string(const uint8_t* u) {
  static const char* hex = "0123456789abcdef";
  std::string s;
  for (uint32_t i = 0; i < VK_UUID_SIZE; ++i) {
    if (i == 4 || i == 6 || i == 8 || i == 10) s += '-';
    s += hex[u[i] >> 4];
    s += hex[u[i] & 15];
  }
  return s;
}

static bool has_ext(const std::vector<VkExtensionProperties>& exts, const char* name) {
  for (auto& e : exts)
    if (std::strcmp(e.extensionName, name) == 0) return true;
  return false;
}

Context::Context() {
  VkApplicationInfo app{VK_STRUCTURE_TYPE_APPLICATION_INFO};
  app.pApplicationName = "hairpt";
  app.pEngineName = "hairlook";
  app.apiVersion = VK_API_VERSION_1_3;

  uint32_t n = 0;
  const char* no_instance = "no Vulkan instance could be created: is a Vulkan driver installed (mesa-vulkan-drivers from "
                            "bookworm-backports) and found (VK_DRIVER_FILES / VK_ICD_FILENAMES)?";
  VkResult r = vkEnumerateInstanceExtensionProperties(nullptr, &n, nullptr);
  std::vector<VkExtensionProperties> exts(n);
  if (r == VK_SUCCESS) r = vkEnumerateInstanceExtensionProperties(nullptr, &n, exts.data());
  if (r != VK_SUCCESS && r != VK_INCOMPLETE)
    throw Error(std::string(no_instance) + " (vkEnumerateInstanceExtensionProperties: " + vk_result_name(r) + ")",
                vk_error_kind(r, ErrorKind::NoDevice));
  exts.resize(n);
  std::vector<const char*> enabled;
  if (has_ext(exts, VK_EXT_DEBUG_UTILS_EXTENSION_NAME)) {
    enabled.push_back(VK_EXT_DEBUG_UTILS_EXTENSION_NAME);
    debug_utils_ = true;
  }
  VkInstanceCreateInfo ci{VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO};
  ci.pApplicationInfo = &app;
  ci.enabledExtensionCount = static_cast<uint32_t>(enabled.size());
  ci.ppEnabledExtensionNames = enabled.data();
  r = vkCreateInstance(&ci, nullptr, &instance);
  if (r != VK_SUCCESS) {
    instance = VK_NULL_HANDLE;
    throw Error(std::string(no_instance) + " (vkCreateInstance: " + vk_result_name(r) + ")",
                vk_error_kind(r, ErrorKind::NoDevice));
  }
  enumerate();
}

Context::~Context() {
  if (device) {
    vkDeviceWaitIdle(device);
    for (KeptBuffer& k : kept_host_) destroy(k.buffer);
    if (pipeline_cache) vkDestroyPipelineCache(device, pipeline_cache, nullptr);
    if (allocator) vmaDestroyAllocator(allocator);
    if (pool) vkDestroyCommandPool(device, pool, nullptr);
    vkDestroyDevice(device, nullptr);
  }
  if (instance) vkDestroyInstance(instance, nullptr);
}

// Tests lower device limits with HAIRPT_TEST_LIMIT_<NAME>=BYTES (never raise them), so that the limit logic
// (frame tiles, chunked compute bindings, refusals) runs on small scenes: STORAGE_BUFFER_RANGE,
// MEMORY_ALLOCATION_SIZE, RAY_DISPATCH_INVOCATIONS. A malformed value is a usage error.
static void lower_limits_for_tests(DeviceInfo& d) {
  auto lower = [&d](const char* env, const char* name, auto& limit) {
    const char* v = std::getenv(env);
    if (!v || !*v) return;
    char* end = nullptr;
    errno = 0;
    const unsigned long long x = std::strtoull(v, &end, 10);
    if (errno || *end || !std::isdigit(static_cast<unsigned char>(v[0])) || x == 0)
      throw UsageError(std::string(env) + " must be a positive integer (got '" + v + "')");
    using L = std::remove_reference_t<decltype(limit)>;
    if (limit == 0 || x < static_cast<unsigned long long>(limit)) {
      limit = static_cast<L>(x);
      d.lowered_limits.push_back(std::string(name) + "=" + std::to_string(x));
    }
  };
  lower("HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE", "maxStorageBufferRange", d.max_storage_buffer_range);
  lower("HAIRPT_TEST_LIMIT_MEMORY_ALLOCATION_SIZE", "maxMemoryAllocationSize", d.max_memory_allocation_size);
  lower("HAIRPT_TEST_LIMIT_RAY_DISPATCH_INVOCATIONS", "maxRayDispatchInvocationCount", d.max_ray_dispatch_invocation_count);
}

void Context::enumerate() {
  uint32_t n = 0;
  VK_CHECK_OR(vkEnumeratePhysicalDevices(instance, &n, nullptr), ErrorKind::NoDevice);
  physicals_.resize(n);
  if (n) {
    const VkResult r = vkEnumeratePhysicalDevices(instance, &n, physicals_.data());
    if (r != VK_SUCCESS && r != VK_INCOMPLETE)
      throw Error("vkEnumeratePhysicalDevices failed: " + vk_result_name(r), vk_error_kind(r, ErrorKind::NoDevice));
    physicals_.resize(n);
  }
  for (uint32_t i = 0; i < n; ++i) {
    VkPhysicalDevice pd = physicals_[i];
    DeviceInfo d;
    d.index = i;
    uint32_t ne = 0;
    vkEnumerateDeviceExtensionProperties(pd, nullptr, &ne, nullptr);
    std::vector<VkExtensionProperties> exts(ne);
    vkEnumerateDeviceExtensionProperties(pd, nullptr, &ne, exts.data());
    bool rt_ext = has_ext(exts, VK_KHR_RAY_TRACING_PIPELINE_EXTENSION_NAME) &&
                  has_ext(exts, VK_KHR_ACCELERATION_STRUCTURE_EXTENSION_NAME) &&
                  has_ext(exts, VK_KHR_DEFERRED_HOST_OPERATIONS_EXTENSION_NAME);
    d.lss_extension = has_ext(exts, VK_NV_RAY_TRACING_LINEAR_SWEPT_SPHERES_EXTENSION_NAME);
    bool rq_ext = has_ext(exts, VK_KHR_RAY_QUERY_EXTENSION_NAME);

    VkPhysicalDeviceRayTracingLinearSweptSpheresFeaturesNV lss{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_LINEAR_SWEPT_SPHERES_FEATURES_NV};
    VkPhysicalDeviceRayQueryFeaturesKHR rq{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_QUERY_FEATURES_KHR};
    VkPhysicalDeviceRayTracingPipelineFeaturesKHR rtp{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_FEATURES_KHR};
    VkPhysicalDeviceAccelerationStructureFeaturesKHR asf{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_FEATURES_KHR};
    VkPhysicalDeviceVulkan12Features v12{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES};
    VkPhysicalDeviceFeatures2 f2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
    f2.pNext = &v12;
    v12.pNext = rt_ext ? static_cast<void*>(&rtp) : nullptr;
    rtp.pNext = &asf;
    asf.pNext = rq_ext ? static_cast<void*>(&rq) : nullptr;
    VkPhysicalDeviceMaintenance5FeaturesKHR m5{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_5_FEATURES_KHR};
    if (d.lss_extension) {
      lss.pNext = f2.pNext;
      f2.pNext = &lss;
    }
    const bool m5_ext = has_ext(exts, VK_KHR_MAINTENANCE_5_EXTENSION_NAME);
    if (m5_ext) {
      m5.pNext = f2.pNext;
      f2.pNext = &m5;
    }
    vkGetPhysicalDeviceFeatures2(pd, &f2);
    d.lss_feature = d.lss_extension && lss.linearSweptSpheres;
    d.maintenance5 = m5_ext && m5.maintenance5;

    VkPhysicalDeviceRayTracingPipelinePropertiesKHR rtprops{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_PROPERTIES_KHR};
    VkPhysicalDeviceAccelerationStructurePropertiesKHR asprops{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_PROPERTIES_KHR};
    VkPhysicalDeviceDriverProperties drv{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES};
    VkPhysicalDeviceIDProperties idp{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ID_PROPERTIES};
    VkPhysicalDeviceMaintenance3Properties m3{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_3_PROPERTIES};
    VkPhysicalDeviceProperties2 p2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
    // Structures of a core version are chained only where the device reports that version.
    VkPhysicalDeviceProperties core{};
    vkGetPhysicalDeviceProperties(pd, &core);
    void** tail = &p2.pNext;
    auto chain = [&tail](auto& st) {
      *tail = &st;
      tail = &st.pNext;
    };
    if (core.apiVersion >= VK_API_VERSION_1_1) chain(idp), chain(m3);
    if (core.apiVersion >= VK_API_VERSION_1_2) chain(drv);
    if (rt_ext) chain(rtprops), chain(asprops);
    vkGetPhysicalDeviceProperties2(pd, &p2);
    const auto& p = p2.properties;
    d.name = p.deviceName;
    d.driver_name = drv.driverName;
    d.driver_info = drv.driverInfo;
    d.driver_id = drv.driverID;
    d.api_version = p.apiVersion;
    d.vendor_id = p.vendorID;
    d.device_id = p.deviceID;
    std::memcpy(d.pipeline_cache_uuid, p.pipelineCacheUUID, VK_UUID_SIZE);
    switch (p.deviceType) {
      case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: d.type = "discrete_gpu"; break;
      case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: d.type = "integrated_gpu"; break;
      case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: d.type = "virtual_gpu"; break;
      case VK_PHYSICAL_DEVICE_TYPE_CPU: d.type = "cpu"; break;
      default: d.type = "other";
    }
    if (drv.driverID == VK_DRIVER_ID_MESA_LLVMPIPE)
      d.backend = "lavapipe";
    else if (drv.driverID == VK_DRIVER_ID_NVIDIA_PROPRIETARY)
      d.backend = "nvidia";
    else
      d.backend = "vulkan";
    if (core.apiVersion >= VK_API_VERSION_1_1) {
      d.uuid = uuid_string(idp.deviceUUID);
      d.driver_uuid = uuid_string(idp.driverUUID);
      d.max_memory_allocation_size = m3.maxMemoryAllocationSize;
    }
    d.timestamp_period_ns = p.limits.timestampPeriod;
    d.timestamps = p.limits.timestampComputeAndGraphics;
    for (int k = 0; k < 3; ++k) d.max_compute_wg_count[k] = p.limits.maxComputeWorkGroupCount[k];
    for (int k = 0; k < 3; ++k) d.max_compute_wg_size[k] = p.limits.maxComputeWorkGroupSize[k];
    d.min_storage_buffer_offset_alignment = static_cast<uint32_t>(std::max<VkDeviceSize>(p.limits.minStorageBufferOffsetAlignment, 1));
    d.max_storage_buffer_range = p.limits.maxStorageBufferRange;
    d.max_image_dimension_2d = p.limits.maxImageDimension2D;
    d.ray_query = rq_ext && rq.rayQuery;
    d.trace_rays_indirect = rt_ext && rtp.rayTracingPipelineTraceRaysIndirect;
    d.ray_tracing_pipeline = rt_ext && rtp.rayTracingPipeline && asf.accelerationStructure &&
                             v12.bufferDeviceAddress && v12.scalarBlockLayout && d.api_version >= VK_API_VERSION_1_2;
    if (!rt_ext)
      d.reason = "no VK_KHR_ray_tracing_pipeline/VK_KHR_acceleration_structure (Mesa lavapipe needs >= 24.3)";
    else if (!d.ray_tracing_pipeline)
      d.reason = "ray-tracing features, buffer device address or scalar block layout not supported";
    // The formats the LSS geometry uses (accel.cpp: float3 positions and float radii, in the float4 vertices):
    // VkFormatProperties3 (Vulkan 1.3 or VK_KHR_format_feature_flags2) carries the radius-buffer bit. Asked only of
    // a device that lists the extension (the bit means nothing elsewhere).
    if (d.lss_extension && (core.apiVersion >= VK_API_VERSION_1_3 ||
                            has_ext(exts, VK_KHR_FORMAT_FEATURE_FLAGS_2_EXTENSION_NAME))) {
      auto buffer_features = [pd](VkFormat f) {
        VkFormatProperties3 f3{VK_STRUCTURE_TYPE_FORMAT_PROPERTIES_3};
        VkFormatProperties2 fp2{VK_STRUCTURE_TYPE_FORMAT_PROPERTIES_2};
        fp2.pNext = &f3;
        vkGetPhysicalDeviceFormatProperties2(pd, f, &fp2);
        return f3.bufferFeatures;
      };
      d.lss_radius_format = (buffer_features(VK_FORMAT_R32_SFLOAT) & HL_FORMAT_FEATURE_2_AS_RADIUS_BUFFER_BIT_NV) != 0;
      d.lss_vertex_format =
          (buffer_features(VK_FORMAT_R32G32B32_SFLOAT) & VK_FORMAT_FEATURE_2_ACCELERATION_STRUCTURE_VERTEX_BUFFER_BIT_KHR) != 0;
    }
    // Native LSS is offered only with every part it uses; else the first missing part is the reason (auto then
    // renders lss_emulated, and geometry.mode lss fails naming it).
    if (!d.ray_tracing_pipeline)
      d.native_lss_reason = "no ray tracing";
    else if (!d.lss_extension)
      d.native_lss_reason = "VK_NV_ray_tracing_linear_swept_spheres is not exposed";
    else if (!d.lss_feature)
      d.native_lss_reason = "VK_NV_ray_tracing_linear_swept_spheres is listed but its linearSweptSpheres feature is off";
    else if (!d.maintenance5)
      d.native_lss_reason = "VK_KHR_maintenance5 (its maintenance5 feature) is missing: the LSS pipeline flag is a Flags2 "
                            "flag";
    else if (!d.lss_radius_format)
      d.native_lss_reason = "VK_FORMAT_R32_SFLOAT lacks ACCELERATION_STRUCTURE_RADIUS_BUFFER_BIT_NV (or "
                            "VkFormatProperties3 cannot be queried): no LSS radius format";
    else if (!d.lss_vertex_format)
      d.native_lss_reason = "VK_FORMAT_R32G32B32_SFLOAT lacks ACCELERATION_STRUCTURE_VERTEX_BUFFER_BIT_KHR";
    d.native_lss = d.native_lss_reason.empty();
    if (rt_ext) {
      d.max_ray_hit_attribute_size = rtprops.maxRayHitAttributeSize;
      d.max_ray_recursion_depth = rtprops.maxRayRecursionDepth;
      d.shader_group_handle_size = rtprops.shaderGroupHandleSize;
      d.shader_group_base_alignment = rtprops.shaderGroupBaseAlignment;
      d.shader_group_handle_alignment = rtprops.shaderGroupHandleAlignment;
      d.min_as_scratch_alignment = asprops.minAccelerationStructureScratchOffsetAlignment;
      d.max_ray_dispatch_invocation_count = rtprops.maxRayDispatchInvocationCount;
    }
    lower_limits_for_tests(d);
    VkPhysicalDeviceMemoryProperties mp;
    vkGetPhysicalDeviceMemoryProperties(pd, &mp);
    for (uint32_t h = 0; h < mp.memoryHeapCount; ++h)
      if (mp.memoryHeaps[h].flags & VK_MEMORY_HEAP_DEVICE_LOCAL_BIT) d.device_local_bytes += mp.memoryHeaps[h].size;
    for (uint32_t t = 0; t < mp.memoryTypeCount; ++t)
      if (mp.memoryTypes[t].propertyFlags & VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT)
        d.host_visible_bytes = std::max<uint64_t>(d.host_visible_bytes, mp.memoryHeaps[mp.memoryTypes[t].heapIndex].size);
    infos_.push_back(d);
  }
}

static int device_rank(const DeviceInfo& d) {
  if (!d.can_trace()) return -1;
  if (d.native_lss) return 3;
  if (d.backend != "lavapipe" && d.type != "cpu") return 2;
  return 1;
}

static bool parse_uuid(const std::string& s, std::string& canonical) {
  if (s.size() != 36) return false;
  canonical.clear();
  for (size_t i = 0; i < s.size(); ++i) {
    const char c = s[i];
    if (i == 8 || i == 13 || i == 18 || i == 23) {
      if (c != '-') return false;
      canonical += c;
    } else if (std::isxdigit(static_cast<unsigned char>(c))) {
      canonical += static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    } else {
      return false;
    }
  }
  return true;
}

// A decimal device index: digits only, below 2^31 (-1 when `spec` is not all digits, -2 when it is too large).
static int64_t parse_index(const std::string& spec) {
  if (spec.empty() || !std::all_of(spec.begin(), spec.end(), [](char c) { return std::isdigit(static_cast<unsigned char>(c)); }))
    return -1;
  int64_t v = 0;
  for (char c : spec) {
    v = v * 10 + (c - '0');
    if (v > INT32_MAX) return -2;
  }
  return v;
}

bool is_device_spec(const std::string& spec) {
  std::string uuid;
  return parse_uuid(spec, uuid) || parse_index(spec) >= 0;
}

void check_device_spec(const std::string& spec) {
  std::string uuid;
  if (parse_uuid(spec, uuid)) return;
  const int64_t i = parse_index(spec);
  if (i == -2)
    throw UsageError("--device " + spec + ": a device index must be below 2^31 (" + std::to_string(INT32_MAX) +
                     "); see `hairpt devices`");
  if (i < 0)
    throw UsageError("--device expects a device index >= 0 or a device UUID (got '" + spec + "'); see `hairpt devices`");
}

int Context::find_device(const std::string& spec) const {
  if (spec.empty()) {
    int best = -1, best_rank = -1;
    for (auto& d : infos_) {
      const int r = device_rank(d);
      if (r > best_rank) best_rank = r, best = static_cast<int>(d.index);
    }
    return best_rank < 0 ? -1 : best;
  }
  std::string uuid;
  if (parse_uuid(spec, uuid)) {
    for (auto& d : infos_)
      if (d.uuid == uuid) return static_cast<int>(d.index);
    std::string msg = "--device " + spec + ": no Vulkan device has this UUID (";
    if (infos_.empty()) msg += "no device present";
    for (size_t i = 0; i < infos_.size(); ++i)
      msg += (i ? ", " : "") + std::to_string(infos_[i].index) + ": " + infos_[i].name + " " +
             (infos_[i].uuid.empty() ? "(no UUID)" : infos_[i].uuid);
    throw NoDeviceError(msg + "; see `hairpt devices`)");
  }
  check_device_spec(spec);
  const int64_t i = parse_index(spec);
  if (i >= static_cast<int64_t>(infos_.size()))
    throw NoDeviceError("--device " + spec + " out of range: " + std::to_string(infos_.size()) +
                        " device(s) present (see `hairpt devices`)");
  return static_cast<int>(i);
}

void Context::open_device(const std::string& spec, bool want_lss) {
  if (infos_.empty())
    throw NoDeviceError("no Vulkan device found (check VK_DRIVER_FILES / VK_ICD_FILENAMES and the driver install)");
  const int found = find_device(spec);
  if (found < 0) {
    std::string msg = "no Vulkan device can trace rays:";
    for (auto& d : infos_) msg += " [" + std::to_string(d.index) + "] " + d.name + ": " + d.reason + ";";
    throw NoDeviceError(msg);
  }
  if (!infos_[found].can_trace())
    throw NoDeviceError("device " + std::to_string(found) + " (" + infos_[found].name + ") cannot trace rays: " +
                        infos_[found].reason);
  chosen_ = static_cast<uint32_t>(found);
  const DeviceInfo& d = infos_[chosen_];
  physical = physicals_[chosen_];
  vkGetPhysicalDeviceMemoryProperties(physical, &mem_props_);

  uint32_t nq = 0;
  vkGetPhysicalDeviceQueueFamilyProperties(physical, &nq, nullptr);
  std::vector<VkQueueFamilyProperties> qf(nq);
  vkGetPhysicalDeviceQueueFamilyProperties(physical, &nq, qf.data());
  queue_family = UINT32_MAX;
  for (uint32_t i = 0; i < nq; ++i)
    if ((qf[i].queueFlags & VK_QUEUE_COMPUTE_BIT) && qf[i].timestampValidBits > 0) {
      queue_family = i;
      break;
    }
  if (queue_family == UINT32_MAX) throw NoDeviceError("device " + d.name + " has no compute queue with timestamps");

  std::vector<const char*> exts = {VK_KHR_RAY_TRACING_PIPELINE_EXTENSION_NAME,
                                   VK_KHR_ACCELERATION_STRUCTURE_EXTENSION_NAME,
                                   VK_KHR_DEFERRED_HOST_OPERATIONS_EXTENSION_NAME};
  lss_enabled_ = want_lss && d.native_lss;
  if (lss_enabled_) {
    exts.push_back(VK_NV_RAY_TRACING_LINEAR_SWEPT_SPHERES_EXTENSION_NAME);
    exts.push_back(VK_KHR_MAINTENANCE_5_EXTENSION_NAME);
  }
  VkPhysicalDeviceRayTracingLinearSweptSpheresFeaturesNV lss{
      VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_LINEAR_SWEPT_SPHERES_FEATURES_NV};
  lss.linearSweptSpheres = VK_TRUE;
  VkPhysicalDeviceMaintenance5FeaturesKHR m5{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_5_FEATURES_KHR};
  m5.maintenance5 = VK_TRUE;
  VkPhysicalDeviceRayTracingPipelineFeaturesKHR rtp{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_FEATURES_KHR};
  rtp.rayTracingPipeline = VK_TRUE;
  rtp.rayTracingPipelineTraceRaysIndirect = d.trace_rays_indirect ? VK_TRUE : VK_FALSE;
  VkPhysicalDeviceAccelerationStructureFeaturesKHR asf{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_FEATURES_KHR};
  asf.accelerationStructure = VK_TRUE;
  VkPhysicalDeviceVulkan12Features v12{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES};
  v12.bufferDeviceAddress = VK_TRUE;
  v12.scalarBlockLayout = VK_TRUE;
  v12.hostQueryReset = VK_TRUE;
  VkPhysicalDeviceFeatures2 f2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
  VkPhysicalDeviceFeatures supported{};
  vkGetPhysicalDeviceFeatures(physical, &supported);
  f2.features.shaderInt64 = supported.shaderInt64;
  f2.pNext = &v12;
  v12.pNext = &rtp;
  rtp.pNext = &asf;
  if (lss_enabled_) {
    asf.pNext = &lss;
    lss.pNext = &m5;
  }
  float prio = 1.f;
  VkDeviceQueueCreateInfo qci{VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO};
  qci.queueFamilyIndex = queue_family;
  qci.queueCount = 1;
  qci.pQueuePriorities = &prio;
  VkDeviceCreateInfo dci{VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO};
  dci.pNext = &f2;
  dci.queueCreateInfoCount = 1;
  dci.pQueueCreateInfos = &qci;
  dci.enabledExtensionCount = static_cast<uint32_t>(exts.size());
  dci.ppEnabledExtensionNames = exts.data();
  VK_CHECK_OR(vkCreateDevice(physical, &dci, nullptr, &device), ErrorKind::NoDevice);
  vkGetDeviceQueue(device, queue_family, 0, &queue);
  VkCommandPoolCreateInfo pci{VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO};
  pci.queueFamilyIndex = queue_family;
  pci.flags = VK_COMMAND_POOL_CREATE_TRANSIENT_BIT;  // one-time command buffers, freed after their submit
  VK_CHECK(vkCreateCommandPool(device, &pci, nullptr, &pool));

#define HL_LOAD(fn)                                                             \
  fn = reinterpret_cast<PFN_##fn>(vkGetDeviceProcAddr(device, #fn));          \
  if (!fn) throw NoDeviceError("device " + d.name + " lacks entry point " #fn);
  HL_LOAD(vkCreateAccelerationStructureKHR)
  HL_LOAD(vkDestroyAccelerationStructureKHR)
  HL_LOAD(vkGetAccelerationStructureBuildSizesKHR)
  HL_LOAD(vkCmdBuildAccelerationStructuresKHR)
  HL_LOAD(vkCmdWriteAccelerationStructuresPropertiesKHR)
  HL_LOAD(vkCmdCopyAccelerationStructureKHR)
  HL_LOAD(vkGetAccelerationStructureDeviceAddressKHR)
  HL_LOAD(vkCreateRayTracingPipelinesKHR)
  HL_LOAD(vkGetRayTracingShaderGroupHandlesKHR)
  HL_LOAD(vkCmdTraceRaysKHR)
  HL_LOAD(vkCmdTraceRaysIndirectKHR)
#undef HL_LOAD
  if (debug_utils_)
    vkSetDebugUtilsObjectNameEXT =
        reinterpret_cast<PFN_vkSetDebugUtilsObjectNameEXT>(vkGetInstanceProcAddr(instance, "vkSetDebugUtilsObjectNameEXT"));

  // One VMA allocator for the device: every buffer is sub-allocated from its memory blocks (one vkAllocateMemory
  // per block, not per buffer), all with VK_MEMORY_ALLOCATE_DEVICE_ADDRESS_BIT. Its Vulkan entry points come from
  // the loader at run time, as the extension functions above do.
  VmaVulkanFunctions vf{};
  vf.vkGetInstanceProcAddr = vkGetInstanceProcAddr;
  vf.vkGetDeviceProcAddr = vkGetDeviceProcAddr;
  VmaAllocatorCreateInfo aci{};
  aci.flags = VMA_ALLOCATOR_CREATE_BUFFER_DEVICE_ADDRESS_BIT;
  aci.physicalDevice = physical;
  aci.device = device;
  aci.instance = instance;
  aci.vulkanApiVersion = std::min<uint32_t>(VK_API_VERSION_1_3, d.api_version);
  aci.pVulkanFunctions = &vf;
  VK_CHECK_OR(vmaCreateAllocator(&aci, &allocator), ErrorKind::NoDevice);
}

std::string pipeline_cache_file(const std::string& dir, const DeviceInfo& d) {
  char id[32];
  std::snprintf(id, sizeof id, "%04x-%04x", d.vendor_id, d.device_id);
  return (std::filesystem::path(dir) / ("hairpt-" + (d.uuid.empty() ? std::string(id) : d.uuid) + ".vkpipelinecache"))
      .string();
}

void Context::open_pipeline_cache(const std::string& spec) {
  if (spec.empty()) return;
  const DeviceInfo& d = info();
  std::error_code ec;
  pipeline_cache_path = std::filesystem::is_directory(spec, ec) ? pipeline_cache_file(spec, d) : spec;
  pipeline_cache_status = "miss";
  std::vector<uint8_t> data;
  std::ifstream f(pipeline_cache_path, std::ios::binary | std::ios::ate);
  if (f) {
    const std::streamoff n = f.tellg();
    if (n > 0 && n < (std::streamoff(1) << 31)) {
      data.resize(size_t(n));
      f.seekg(0);
      f.read(reinterpret_cast<char*>(data.data()), n);
      if (!f) data.clear(), pipeline_cache_warning = "cannot read it";
    } else {
      pipeline_cache_warning = n == 0 ? "it is empty" : "it is too large";
    }
  }
  // VkPipelineCacheHeaderVersionOne: headerSize, headerVersion, vendorID, deviceID (uint32 each), pipelineCacheUUID.
  if (!data.empty()) {
    auto u32 = [&data](size_t at) {
      uint32_t v;
      std::memcpy(&v, &data[at], 4);
      return v;
    };
    const size_t header = 16 + VK_UUID_SIZE;
    if (data.size() < header)
      pipeline_cache_warning = "it is shorter than a pipeline-cache header (" + std::to_string(data.size()) + " bytes)";
    else if (u32(0) < header || u32(0) > data.size() || u32(4) != VK_PIPELINE_CACHE_HEADER_VERSION_ONE)
      pipeline_cache_warning = "its header is not a Vulkan pipeline-cache header";
    else if (u32(8) != d.vendor_id || u32(12) != d.device_id ||
             std::memcmp(&data[16], d.pipeline_cache_uuid, VK_UUID_SIZE) != 0)
      pipeline_cache_warning = "it was written for another device or driver (vendorID, deviceID or pipelineCacheUUID)";
  }
  if (!pipeline_cache_warning.empty()) data.clear();
  VkPipelineCacheCreateInfo ci{VK_STRUCTURE_TYPE_PIPELINE_CACHE_CREATE_INFO};
  ci.initialDataSize = data.size();
  ci.pInitialData = data.empty() ? nullptr : data.data();
  VkResult r = vkCreatePipelineCache(device, &ci, nullptr, &pipeline_cache);
  if (r != VK_SUCCESS && !data.empty()) {  // a driver that refuses the data: start empty
    pipeline_cache_warning = "the driver refused its data (" + vk_result_name(r) + ")";
    data.clear();
    ci.initialDataSize = 0;
    ci.pInitialData = nullptr;
    r = vkCreatePipelineCache(device, &ci, nullptr, &pipeline_cache);
  }
  if (r != VK_SUCCESS) {  // no cache at all: render without one (never a failure of the render)
    pipeline_cache = VK_NULL_HANDLE;
    pipeline_cache_warning = "vkCreatePipelineCache failed: " + vk_result_name(r);
    pipeline_cache_status = "off";
  } else if (!data.empty()) {
    pipeline_cache_status = "hit";
  }
  pipeline_cache_loaded_bytes = data.size();
  pipeline_cache_loaded_ = std::move(data);
  if (!pipeline_cache_warning.empty())
    std::cerr << "hairpt: warning: pipeline cache " << pipeline_cache_path << " not used: " << pipeline_cache_warning
              << "; starting with an empty cache" << std::endl;
}

void Context::save_pipeline_cache() {
  if (!pipeline_cache || pipeline_cache_path.empty()) return;
  size_t n = 0;
  std::vector<uint8_t> data;
  VkResult r = vkGetPipelineCacheData(device, pipeline_cache, &n, nullptr);
  if (r == VK_SUCCESS && n) {
    data.resize(n);
    r = vkGetPipelineCacheData(device, pipeline_cache, &n, data.data());
    data.resize(n);
  }
  if (r != VK_SUCCESS || data.empty()) return;  // (VK_INCOMPLETE: the cache grew in between; left for next time)
  pipeline_cache_saved_bytes = data.size();
  if (data == pipeline_cache_loaded_) return;  // unchanged: nothing to write
  namespace fs = std::filesystem;
  const fs::path target(pipeline_cache_path);
  const fs::path tmp = target.parent_path() / ("." + target.filename().string() + "." + std::to_string(getpid()) + ".tmp");
  std::string why;
  {
    std::error_code ec;
    if (!target.parent_path().empty()) fs::create_directories(target.parent_path(), ec);
    std::ofstream o(tmp, std::ios::binary | std::ios::trunc);
    o.write(reinterpret_cast<const char*>(data.data()), static_cast<std::streamsize>(data.size()));
    o.flush();
    if (!o) why = "cannot write " + tmp.string();
  }
  if (why.empty()) {
    std::error_code ec;
    fs::rename(tmp, target, ec);
    if (ec) why = "cannot rename it into place: " + ec.message();
  }
  if (!why.empty()) {
    std::error_code ec;
    fs::remove(tmp, ec);
    std::cerr << "hairpt: warning: pipeline cache " << pipeline_cache_path << " not saved: " << why << std::endl;
    return;
  }
  pipeline_cache_written = true;
  pipeline_cache_loaded_ = std::move(data);
}

void Context::name_object(uint64_t handle, VkObjectType type, const char* name) {
  if (!vkSetDebugUtilsObjectNameEXT || !name) return;
  VkDebugUtilsObjectNameInfoEXT ni{VK_STRUCTURE_TYPE_DEBUG_UTILS_OBJECT_NAME_INFO_EXT};
  ni.objectType = type;
  ni.objectHandle = handle;
  ni.pObjectName = name;
  vkSetDebugUtilsObjectNameEXT(device, &ni);
}

Buffer Context::create_buffer(VkDeviceSize size, VkBufferUsageFlags usage, MemUse use, const char* name) {
  Buffer b;
  b.size = std::max<VkDeviceSize>(size, 16);
  b.usage = usage;
  VkBufferCreateInfo bci{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
  bci.size = b.size;
  bci.usage = usage | VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT | VK_BUFFER_USAGE_TRANSFER_DST_BIT |
              VK_BUFFER_USAGE_TRANSFER_SRC_BIT;
  const std::string what = name ? name : "buffer";
  const DeviceInfo& di = infos_[chosen_];
  if (di.max_memory_allocation_size && b.size > di.max_memory_allocation_size)
    throw OutOfMemoryError(what + " needs " + std::to_string(b.size) + " bytes, more than one allocation of " +
                           di.name + " may hold (maxMemoryAllocationSize " +
                           std::to_string(di.max_memory_allocation_size) + ")");
  // GpuOnly: device-local, never mapped. Upload: host-visible and coherent, written sequentially (VMA prefers
  // device-local host-visible memory for buffers the device reads, as before). Readback (and staging): host-visible,
  // coherent, preferably cached. VMA falls back to another memory type with the required flags when one is full.
  VmaAllocationCreateInfo aci{};
  switch (use) {
    case MemUse::GpuOnly:
      aci.usage = VMA_MEMORY_USAGE_AUTO_PREFER_DEVICE;
      break;
    case MemUse::Upload:
      aci.usage = VMA_MEMORY_USAGE_AUTO;
      aci.flags = VMA_ALLOCATION_CREATE_HOST_ACCESS_SEQUENTIAL_WRITE_BIT | VMA_ALLOCATION_CREATE_MAPPED_BIT;
      aci.requiredFlags = VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
      break;
    case MemUse::Readback:
      aci.usage = VMA_MEMORY_USAGE_AUTO_PREFER_HOST;
      aci.flags = VMA_ALLOCATION_CREATE_HOST_ACCESS_RANDOM_BIT | VMA_ALLOCATION_CREATE_MAPPED_BIT;
      aci.requiredFlags = VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
      aci.preferredFlags = VK_MEMORY_PROPERTY_HOST_CACHED_BIT;
      break;
  }
  VmaAllocationInfo ai{};
  const VkResult r = vmaCreateBuffer(allocator, &bci, &aci, &b.buffer, &b.allocation, &ai);
  if (r != VK_SUCCESS) {
    b.buffer = VK_NULL_HANDLE;
    throw Error("allocating " + std::to_string(b.size) + " bytes for " + what + " failed: " + vk_result_name(r) +
                    " (" + std::to_string(bytes_now_) + " bytes of buffers allocated before it)",
                vk_error_kind(r, ErrorKind::OutOfMemory));
  }
  b.mapped = use == MemUse::GpuOnly ? nullptr : ai.pMappedData;
  if (use != MemUse::GpuOnly && !b.mapped) {
    vmaDestroyBuffer(allocator, b.buffer, b.allocation);
    throw Error("the host-visible memory of " + what + " is not mapped", ErrorKind::Internal);
  }
  const VkMemoryPropertyFlags flags = mem_props_.memoryTypes[ai.memoryType].propertyFlags;
  b.device_local = use == MemUse::GpuOnly && (flags & VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT);
  b.bytes = ai.size;
  VkBufferDeviceAddressInfo dai{VK_STRUCTURE_TYPE_BUFFER_DEVICE_ADDRESS_INFO};
  dai.buffer = b.buffer;
  b.address = vkGetBufferDeviceAddress(device, &dai);
  bytes_now_ += b.bytes;
  bytes_peak_ = std::max(bytes_peak_, bytes_now_);
  if (b.device_local) {
    device_now_ += b.bytes;
    device_peak_ = std::max(device_peak_, device_now_);
  } else {
    host_now_ += b.bytes;
    host_peak_ = std::max(host_peak_, host_now_);
  }
  name_object(reinterpret_cast<uint64_t>(b.buffer), VK_OBJECT_TYPE_BUFFER, name);
  return b;
}

void Context::destroy(Buffer& b) {
  if (!b.buffer) return;
  bytes_now_ -= std::min<uint64_t>(bytes_now_, b.bytes);
  uint64_t& bucket = b.device_local ? device_now_ : host_now_;
  bucket -= std::min<uint64_t>(bucket, b.bytes);
  vmaDestroyBuffer(allocator, b.buffer, b.allocation);
  b = Buffer{};
}

void Context::upload(Buffer& b, const void* data, VkDeviceSize size, VkDeviceSize offset) {
  Uploader up(*this, size);
  up.upload(b, data, size, offset);
  up.flush();
}

void Context::download(const Buffer& b, void* data, VkDeviceSize size) {
  if (size == 0) return;
  if (size > b.size) throw Error("download past the end of a buffer");
  if (b.mapped) {
    std::memcpy(data, b.mapped, size);
    return;
  }
  Buffer staging = host_buffer(size, VK_BUFFER_USAGE_TRANSFER_DST_BIT, MemUse::Readback, "readback");
  try {
    VkCommandBuffer cmd = begin_commands();
    VkBufferCopy region{0, 0, size};
    vkCmdCopyBuffer(cmd, b.buffer, staging.buffer, 1, &region);
    submit_and_wait(cmd);
    std::memcpy(data, staging.mapped, size);
  } catch (...) {
    destroy(staging);
    throw;
  }
  release_host_buffer(staging);
}

// The largest transfer buffer a warm renderer keeps (a larger one is freed after its transfer).
static constexpr VkDeviceSize kKeepHostBufferMax = VkDeviceSize(256) << 20;

Buffer Context::host_buffer(VkDeviceSize size, VkBufferUsageFlags usage, MemUse use, const char* name) {
  for (size_t i = 0; i < kept_host_.size(); ++i)
    if (kept_host_[i].usage == usage && kept_host_[i].buffer.size >= size) {
      Buffer b = kept_host_[i].buffer;
      kept_host_.erase(kept_host_.begin() + long(i));
      return b;
    }
  return create_buffer(size, usage, use, name);
}

void Context::release_host_buffer(Buffer& b) {
  if (!b.buffer) return;
  const VkBufferUsageFlags usage = b.usage;
  if (!keep_host_buffers || b.size > kKeepHostBufferMax) {
    destroy(b);
    return;
  }
  for (size_t i = 0; i < kept_host_.size(); ++i)
    if (kept_host_[i].usage == usage) {  // one of each usage: the larger stays
      if (kept_host_[i].buffer.size >= b.size) {
        destroy(b);
        return;
      }
      destroy(kept_host_[i].buffer);
      kept_host_.erase(kept_host_.begin() + long(i));
      break;
    }
  kept_host_.push_back({b, usage});
  b = Buffer{};
}

// Tests lower the staging budget with HAIRPT_TEST_STAGING_BUDGET=BYTES (never raise it), so that the flush-and-reuse
// path runs on small scenes.
static VkDeviceSize staging_budget(VkDeviceSize budget) {
  const char* v = std::getenv("HAIRPT_TEST_STAGING_BUDGET");
  if (!v || !*v) return budget;
  char* end = nullptr;
  errno = 0;
  const unsigned long long x = std::strtoull(v, &end, 10);
  if (errno || *end || !std::isdigit(static_cast<unsigned char>(v[0])) || x < 256)
    throw UsageError(std::string("HAIRPT_TEST_STAGING_BUDGET must be an integer >= 256 (got '") + v + "')");
  return std::min<VkDeviceSize>(budget, x);
}

Uploader::Uploader(Context& ctx, VkDeviceSize expected, VkDeviceSize budget)
    : ctx_(ctx), expected_(expected), budget_(staging_budget(std::max<VkDeviceSize>(budget, 1 << 16))) {
  // (a staging buffer is one allocation: never larger than the device allows one to be)
  const uint64_t max_alloc = ctx.info().max_memory_allocation_size;
  if (max_alloc) budget_ = std::min<VkDeviceSize>(budget_, std::max<uint64_t>(max_alloc / 16 * 16, 16));
}

Uploader::~Uploader() {
  if (cmd_) {  // copies never flushed (an error is unwinding): dropped, not submitted
    vkEndCommandBuffer(cmd_);
    vkFreeCommandBuffers(ctx_.device, ctx_.pool, 1, &cmd_);
  }
  ctx_.release_host_buffer(staging_);
}

void Uploader::upload(Buffer& dst, const void* data, VkDeviceSize size, VkDeviceSize offset) {
  if (size == 0) return;
  if (offset + size > dst.size) throw Error("upload past the end of a buffer");
  if (dst.mapped) {
    std::memcpy(static_cast<char*>(dst.mapped) + offset, data, size);
    return;
  }
  const char* src = static_cast<const char*>(data);
  while (size > 0) {
    // Room in the staging buffer: flush what is recorded when the next piece does not fit; grow the buffer (up to
    // the budget) when even an empty one would be too small for it.
    const VkDeviceSize want = std::min(size, budget_);
    if (staging_.size - used_ < want && used_ > 0) flush();
    if (staging_.size < want) {
      ctx_.destroy(staging_);
      const VkDeviceSize grown =
          std::min(budget_, std::max({want, 2 * staging_.size, expected_, VkDeviceSize(1) << 16}));  // (budget: <= 64 KiB only in tests)
      // written once, in order, by the host: write-combined memory where the device has it (a warm renderer's
      // kept staging buffer when it is large enough)
      staging_ = ctx_.host_buffer(grown, VK_BUFFER_USAGE_TRANSFER_SRC_BIT, MemUse::Upload, "staging");
      if (staging_.size > budget_) {  // a kept buffer larger than this upload's budget (tests lower it): not used
        ctx_.destroy(staging_);
        staging_ = ctx_.create_buffer(grown, VK_BUFFER_USAGE_TRANSFER_SRC_BIT, MemUse::Upload, "staging");
      }
    }
    const VkDeviceSize n = std::min(size, staging_.size - used_);
    std::memcpy(static_cast<char*>(staging_.mapped) + used_, src, n);
    if (!cmd_) cmd_ = ctx_.begin_commands();
    VkBufferCopy region{used_, offset, n};
    vkCmdCopyBuffer(cmd_, staging_.buffer, dst.buffer, 1, &region);
    used_ = (used_ + n + 15) / 16 * 16;
    used_ = std::min(used_, staging_.size);
    src += n, offset += n, size -= n;
  }
}

void Uploader::flush() {
  if (!cmd_) return;
  VkCommandBuffer cmd = cmd_;
  cmd_ = VK_NULL_HANDLE;
  used_ = 0;
  ctx_.submit_and_wait(cmd);  // its closing barrier makes the copies visible to every later submission
  ++submits_;
}

VkCommandBuffer Context::begin_commands() {
  VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
  ai.commandPool = pool;
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  VkCommandBuffer cmd;
  VK_CHECK(vkAllocateCommandBuffers(device, &ai, &cmd));
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  bi.flags = VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT;
  VK_CHECK(vkBeginCommandBuffer(cmd, &bi));
  return cmd;
}

void Context::submit_and_wait(VkCommandBuffer cmd) {
  // Every write of the command buffer made available and visible to the host (the caller reads mapped memory
  // once the fence has signalled, which alone does not make device writes visible) and to later submissions.
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_MEMORY_WRITE_BIT;
  mb.dstAccessMask = VK_ACCESS_HOST_READ_BIT | VK_ACCESS_HOST_WRITE_BIT | VK_ACCESS_MEMORY_READ_BIT |
                     VK_ACCESS_MEMORY_WRITE_BIT;
  const VkPipelineStageFlags used = VK_PIPELINE_STAGE_TRANSFER_BIT | VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT |
                                    VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR |
                                    VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR;
  vkCmdPipelineBarrier(cmd, used, used | VK_PIPELINE_STAGE_HOST_BIT, 0, 1, &mb, 0, nullptr, 0, nullptr);
  VK_CHECK(vkEndCommandBuffer(cmd));
  VkFenceCreateInfo fci{VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
  VkFence fence;
  VK_CHECK(vkCreateFence(device, &fci, nullptr, &fence));
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &cmd;
  VK_CHECK(vkQueueSubmit(queue, 1, &si, fence));
  VK_CHECK(vkWaitForFences(device, 1, &fence, VK_TRUE, UINT64_MAX));
  vkDestroyFence(device, fence, nullptr);
  vkFreeCommandBuffers(device, pool, 1, &cmd);
}

std::string devices_json(const std::vector<DeviceInfo>& infos, int chosen) {
  nlohmann::json arr = nlohmann::json::array();
  for (auto& d : infos) {
    nlohmann::json j;
    j["index"] = d.index;
    j["uuid"] = d.uuid;                // "" for a Vulkan 1.0 device (no VkPhysicalDeviceIDProperties)
    j["driver_uuid"] = d.driver_uuid;
    j["name"] = d.name;
    j["type"] = d.type;
    j["backend"] = d.backend;
    j["driver"] = {{"name", d.driver_name}, {"info", d.driver_info}, {"id", d.driver_id}};
    j["api_version"] = std::to_string(VK_API_VERSION_MAJOR(d.api_version)) + "." +
                       std::to_string(VK_API_VERSION_MINOR(d.api_version)) + "." +
                       std::to_string(VK_API_VERSION_PATCH(d.api_version));
    j["vendor_id"] = d.vendor_id;
    j["device_id"] = d.device_id;
    j["ray_tracing_pipeline"] = d.ray_tracing_pipeline;
    j["ray_query"] = d.ray_query;
    j["trace_rays_indirect"] = d.trace_rays_indirect;
    j["native_lss"] = d.native_lss;
    j["lss_extension"] = d.lss_extension;
    j["maintenance5"] = d.maintenance5;
    j["lss_feature"] = d.lss_feature;
    j["lss_radius_format"] = d.lss_radius_format;
    j["lss_vertex_format"] = d.lss_vertex_format;
    if (!d.native_lss) j["native_lss_reason"] = d.native_lss_reason;
    j["memory"] = {{"device_local_bytes", d.device_local_bytes}, {"host_visible_bytes", d.host_visible_bytes}};
    j["limits"] = {{"max_ray_hit_attribute_size", d.max_ray_hit_attribute_size},
                   {"max_ray_recursion_depth", d.max_ray_recursion_depth},
                   {"shader_group_handle_size", d.shader_group_handle_size},
                   {"timestamp_period_ns", d.timestamp_period_ns},
                   {"max_storage_buffer_range", d.max_storage_buffer_range},
                   {"max_memory_allocation_size",
                    d.max_memory_allocation_size ? nlohmann::json(d.max_memory_allocation_size) : nlohmann::json()},
                   {"max_image_dimension_2d", d.max_image_dimension_2d},
                   {"max_ray_dispatch_invocation_count", d.max_ray_dispatch_invocation_count},
                   {"min_storage_buffer_offset_alignment", d.min_storage_buffer_offset_alignment},
                   {"max_compute_work_group_count",
                    {d.max_compute_wg_count[0], d.max_compute_wg_count[1], d.max_compute_wg_count[2]}}};
    if (!d.lowered_limits.empty()) j["limits"]["lowered_for_tests"] = d.lowered_limits;
    j["can_trace"] = d.can_trace();
    if (!d.reason.empty()) j["reason"] = d.reason;
    j["selected"] = static_cast<int>(d.index) == chosen;
    arr.push_back(j);
  }
  nlohmann::ordered_json out;
  out["version"] = 1;
  out["selected"] = chosen >= 0 ? nlohmann::ordered_json(chosen) : nlohmann::ordered_json();
  out["devices"] = nlohmann::ordered_json::parse(arr.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace));
  return out.dump(2, ' ', false, nlohmann::json::error_handler_t::replace);
}

}  // namespace hl
