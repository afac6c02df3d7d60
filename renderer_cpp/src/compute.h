// Compute pipelines over storage buffers: the hair compute passes (skinning, BLAS inputs) and the probes that run
// the shipped shader code for tests.
#pragma once
#include <string>
#include <utility>
#include <vector>

#include "vk_context.h"

namespace hl {

VkShaderModule load_shader(Context& ctx, const std::string& dir, const std::string& name);

class ComputeKernel {
 public:
  // `bindings`: the storage-buffer binding numbers the shader declares; `push_size`: its push-constant bytes.
  ComputeKernel(Context& ctx, const std::string& dir, const std::string& name, std::vector<uint32_t> bindings,
                uint32_t push_size, uint32_t max_sets = 16);
  ~ComputeKernel();
  ComputeKernel(const ComputeKernel&) = delete;
  ComputeKernel& operator=(const ComputeKernel&) = delete;

  // One storage-buffer binding of a set: the buffer (null: an unused binding) and, optionally, the part of it
  // bound (offset a multiple of minStorageBufferOffsetAlignment; VK_WHOLE_SIZE: to its end).
  struct Binding {
    uint32_t binding = 0;
    const Buffer* buffer = nullptr;
    VkDeviceSize offset = 0, range = VK_WHOLE_SIZE;
  };
  // Returns every set made so far to the kernel's pool (a warm renderer reuses a kernel across renders).
  void reset_sets();
  uint32_t max_sets() const { return max_sets_; }
  // A descriptor set with buffers[i] at binding i of `bindings`.
  VkDescriptorSet make_set(const std::vector<Binding>& buffers);
  // Binds the kernel and `set`, pushes `push`, dispatches ceil(count / local_size) groups in chunks that stay
  // within maxComputeWorkGroupCount. `base_offset_in_push` >= 0 names the uint slot of `push` that receives each
  // chunk's first index (chunks then cover disjoint ranges); -1 means count must fit one dispatch.
  void dispatch(VkCommandBuffer cmd, VkDescriptorSet set, const void* push, uint32_t count, uint32_t local_size = 64,
                int base_offset_in_push = -1);

 private:
  Context& ctx_;
  std::vector<uint32_t> bindings_;
  uint32_t push_size_;
  uint32_t max_sets_ = 0;
  Buffer dummy_;
  VkDescriptorSetLayout set_layout_ = VK_NULL_HANDLE;
  VkPipelineLayout layout_ = VK_NULL_HANDLE;
  VkPipeline pipeline_ = VK_NULL_HANDLE;
  VkDescriptorPool pool_ = VK_NULL_HANDLE;
};

void compute_barrier(VkCommandBuffer cmd, VkPipelineStageFlags dst_stage, VkAccessFlags dst_access);

}  // namespace hl
