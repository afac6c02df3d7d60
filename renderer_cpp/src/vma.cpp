// The one translation unit that compiles AMD's Vulkan Memory Allocator (renderer_cpp/third_party/vma). Vulkan entry
// points are fetched at run time from the loader (vkGetInstanceProcAddr / vkGetDeviceProcAddr, which the Context
// passes in), as the rest of hairpt does for extension functions.
#define VMA_IMPLEMENTATION
#define VMA_STATIC_VULKAN_FUNCTIONS 0
#define VMA_DYNAMIC_VULKAN_FUNCTIONS 1
#include <vk_mem_alloc.h>
