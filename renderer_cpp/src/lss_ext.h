// Declarations for VK_NV_ray_tracing_linear_swept_spheres (extension 430) and the part of VK_KHR_maintenance5
// we use (VkPipelineCreateFlags2CreateInfoKHR), for Vulkan headers older than 1.4.307 / 1.3.246.
// Values are those of the Vulkan registry (vk.xml); each block is guarded so newer headers win.
#pragma once
#include <vulkan/vulkan.h>

#ifndef VK_NV_ray_tracing_linear_swept_spheres
#define VK_NV_ray_tracing_linear_swept_spheres 1
#define VK_NV_RAY_TRACING_LINEAR_SWEPT_SPHERES_EXTENSION_NAME "VK_NV_ray_tracing_linear_swept_spheres"
#define HL_DECLARE_LSS 1

static constexpr VkStructureType VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_LINEAR_SWEPT_SPHERES_FEATURES_NV =
    static_cast<VkStructureType>(1000429008);
static constexpr VkStructureType VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_LINEAR_SWEPT_SPHERES_DATA_NV =
    static_cast<VkStructureType>(1000429009);
static constexpr VkGeometryTypeKHR VK_GEOMETRY_TYPE_LINEAR_SWEPT_SPHERES_NV = static_cast<VkGeometryTypeKHR>(1000429005);

typedef enum VkRayTracingLssIndexingModeNV {
  VK_RAY_TRACING_LSS_INDEXING_MODE_LIST_NV = 0,
  VK_RAY_TRACING_LSS_INDEXING_MODE_SUCCESSIVE_NV = 1,
} VkRayTracingLssIndexingModeNV;

typedef enum VkRayTracingLssPrimitiveEndCapsModeNV {
  VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_NONE_NV = 0,
  VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_CHAINED_NV = 1,
} VkRayTracingLssPrimitiveEndCapsModeNV;

typedef struct VkPhysicalDeviceRayTracingLinearSweptSpheresFeaturesNV {
  VkStructureType sType;
  void* pNext;
  VkBool32 spheres;
  VkBool32 linearSweptSpheres;
} VkPhysicalDeviceRayTracingLinearSweptSpheresFeaturesNV;

typedef struct VkAccelerationStructureGeometryLinearSweptSpheresDataNV {
  VkStructureType sType;
  const void* pNext;
  VkFormat vertexFormat;
  VkDeviceOrHostAddressConstKHR vertexData;
  VkDeviceSize vertexStride;
  VkFormat radiusFormat;
  VkDeviceOrHostAddressConstKHR radiusData;
  VkDeviceSize radiusStride;
  VkIndexType indexType;
  VkDeviceOrHostAddressConstKHR indexData;
  VkDeviceSize indexStride;
  VkRayTracingLssIndexingModeNV indexingMode;
  VkRayTracingLssPrimitiveEndCapsModeNV endCapsMode;
} VkAccelerationStructureGeometryLinearSweptSpheresDataNV;
#endif

#ifndef VK_KHR_maintenance5
#define VK_KHR_MAINTENANCE_5_EXTENSION_NAME "VK_KHR_maintenance5"
typedef VkFlags64 VkPipelineCreateFlags2KHR;
static constexpr VkStructureType VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_5_FEATURES_KHR =
    static_cast<VkStructureType>(1000470000);
static constexpr VkStructureType VK_STRUCTURE_TYPE_PIPELINE_CREATE_FLAGS_2_CREATE_INFO_KHR =
    static_cast<VkStructureType>(1000470005);
typedef struct VkPhysicalDeviceMaintenance5FeaturesKHR {
  VkStructureType sType;
  void* pNext;
  VkBool32 maintenance5;
} VkPhysicalDeviceMaintenance5FeaturesKHR;
typedef struct VkPipelineCreateFlags2CreateInfoKHR {
  VkStructureType sType;
  const void* pNext;
  VkPipelineCreateFlags2KHR flags;
} VkPipelineCreateFlags2CreateInfoKHR;
#endif

// Format feature (VkFormatProperties3::bufferFeatures) a radius format of an LSS geometry needs (bit 51 of
// VkFormatFeatureFlagBits2, VK_FORMAT_FEATURE_2_ACCELERATION_STRUCTURE_RADIUS_BUFFER_BIT_NV).
static constexpr VkFormatFeatureFlags2 HL_FORMAT_FEATURE_2_AS_RADIUS_BUFFER_BIT_NV = 0x8000000000000ULL;
static_assert(HL_FORMAT_FEATURE_2_AS_RADIUS_BUFFER_BIT_NV == (1ULL << 51), "radius buffer format feature bit");

// Pipeline flag that lets a ray-tracing pipeline see sphere and LSS geometry (Flags2 only).
static constexpr VkPipelineCreateFlags2KHR HL_PIPELINE_CREATE_2_ALLOW_SPHERES_AND_LSS_BIT_NV = 0x200000000ULL;
// VK_PIPELINE_CREATE_2_RAY_TRACING_SKIP_... etc. are not used. Ray-tracing pipeline flags we need in Flags2 form:
static constexpr VkPipelineCreateFlags2KHR HL_PIPELINE_CREATE_2_NONE = 0;
