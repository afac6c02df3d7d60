#include "compute.h"

#include <algorithm>
#include <chrono>
#include <cstring>
#include <fstream>

namespace hl {

VkShaderModule load_shader(Context& ctx, const std::string& dir, const std::string& name) {
  const std::string path = dir + "/" + name + ".spv";
  std::ifstream f(path, std::ios::binary | std::ios::ate);
  if (!f) throw Error("shader " + path + " not found (was the renderer built? set HAIRLOOK_SHADER_DIR)");
  const size_t bytes = static_cast<size_t>(f.tellg());
  if (bytes == 0 || bytes % 4) throw Error("shader " + path + " is not SPIR-V");
  std::vector<uint32_t> words(bytes / 4);
  f.seekg(0);
  f.read(reinterpret_cast<char*>(words.data()), static_cast<std::streamsize>(bytes));
  VkShaderModuleCreateInfo ci{VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO};
  ci.codeSize = bytes;
  ci.pCode = words.data();
  VkShaderModule m;
  VK_CHECK(vkCreateShaderModule(ctx.device, &ci, nullptr, &m));
  ctx.name_object(reinterpret_cast<uint64_t>(m), VK_OBJECT_TYPE_SHADER_MODULE, name.c_str());
  return m;
}

ComputeKernel::ComputeKernel(Context& ctx, const std::string& dir, const std::string& name,
                             std::vector<uint32_t> bindings, uint32_t push_size, uint32_t max_sets)
    : ctx_(ctx), bindings_(std::move(bindings)), push_size_(push_size), max_sets_(max_sets) {
  dummy_ = ctx.create_buffer(16, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly, "unused binding");
  std::vector<VkDescriptorSetLayoutBinding> lb;
  for (uint32_t b : bindings_) lb.push_back({b, VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, 1, VK_SHADER_STAGE_COMPUTE_BIT, nullptr});
  VkDescriptorSetLayoutCreateInfo li{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  li.bindingCount = static_cast<uint32_t>(lb.size());
  li.pBindings = lb.data();
  VK_CHECK(vkCreateDescriptorSetLayout(ctx.device, &li, nullptr, &set_layout_));
  VkPushConstantRange pcr{VK_SHADER_STAGE_COMPUTE_BIT, 0, push_size};
  VkPipelineLayoutCreateInfo pli{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  pli.setLayoutCount = 1;
  pli.pSetLayouts = &set_layout_;
  pli.pushConstantRangeCount = push_size ? 1 : 0;
  pli.pPushConstantRanges = &pcr;
  VK_CHECK(vkCreatePipelineLayout(ctx.device, &pli, nullptr, &layout_));
  VkComputePipelineCreateInfo ci{VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO};
  ci.stage = {VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO};
  ci.stage.stage = VK_SHADER_STAGE_COMPUTE_BIT;
  ci.stage.module = load_shader(ctx, dir, name);
  ci.stage.pName = "main";
  ci.layout = layout_;
  const auto t0 = std::chrono::steady_clock::now();
  VK_CHECK(vkCreateComputePipelines(ctx.device, ctx.pipeline_cache, 1, &ci, nullptr, &pipeline_));
  ctx.compute_pipeline_ms += std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  vkDestroyShaderModule(ctx.device, ci.stage.module, nullptr);
  VkDescriptorPoolSize ps{VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, static_cast<uint32_t>(bindings_.size()) * max_sets};
  VkDescriptorPoolCreateInfo dpi{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
  dpi.maxSets = max_sets;
  dpi.poolSizeCount = 1;
  dpi.pPoolSizes = &ps;
  VK_CHECK(vkCreateDescriptorPool(ctx.device, &dpi, nullptr, &pool_));
}

void ComputeKernel::reset_sets() { VK_CHECK(vkResetDescriptorPool(ctx_.device, pool_, 0)); }

ComputeKernel::~ComputeKernel() {
  vkDestroyPipeline(ctx_.device, pipeline_, nullptr);
  vkDestroyPipelineLayout(ctx_.device, layout_, nullptr);
  vkDestroyDescriptorPool(ctx_.device, pool_, nullptr);
  vkDestroyDescriptorSetLayout(ctx_.device, set_layout_, nullptr);
  ctx_.destroy(dummy_);
}

VkDescriptorSet ComputeKernel::make_set(const std::vector<Binding>& buffers) {
  VkDescriptorSetAllocateInfo dai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
  dai.descriptorPool = pool_;
  dai.descriptorSetCount = 1;
  dai.pSetLayouts = &set_layout_;
  VkDescriptorSet set;
  VK_CHECK(vkAllocateDescriptorSets(ctx_.device, &dai, &set));
  std::vector<VkDescriptorBufferInfo> bi(bindings_.size());
  std::vector<VkWriteDescriptorSet> w(bindings_.size());
  for (size_t i = 0; i < bindings_.size(); ++i) {
    bi[i] = {dummy_.buffer, 0, VK_WHOLE_SIZE};
    for (const Binding& b : buffers)
      if (b.binding == bindings_[i] && b.buffer && b.buffer->buffer) bi[i] = {b.buffer->buffer, b.offset, b.range};
    w[i] = {VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
    w[i].dstSet = set;
    w[i].dstBinding = bindings_[i];
    w[i].descriptorCount = 1;
    w[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
    w[i].pBufferInfo = &bi[i];
  }
  vkUpdateDescriptorSets(ctx_.device, static_cast<uint32_t>(w.size()), w.data(), 0, nullptr);
  return set;
}

void ComputeKernel::dispatch(VkCommandBuffer cmd, VkDescriptorSet set, const void* push, uint32_t count,
                             uint32_t local_size, int base_offset_in_push) {
  if (count == 0) return;
  vkCmdBindPipeline(cmd, VK_PIPELINE_BIND_POINT_COMPUTE, pipeline_);
  vkCmdBindDescriptorSets(cmd, VK_PIPELINE_BIND_POINT_COMPUTE, layout_, 0, 1, &set, 0, nullptr);
  const uint64_t groups = (uint64_t(count) + local_size - 1) / local_size;
  const uint32_t limit = std::max<uint32_t>(ctx_.info().max_compute_wg_count[0], 65535);
  if (base_offset_in_push < 0 || groups <= limit) {
    if (groups > limit)
      throw NoDeviceError("compute dispatch of " + std::to_string(count) +
                          " items exceeds the device limit (maxComputeWorkGroupCount[0] " + std::to_string(limit) + ")");
    if (push_size_) vkCmdPushConstants(cmd, layout_, VK_SHADER_STAGE_COMPUTE_BIT, 0, push_size_, push);
    vkCmdDispatch(cmd, static_cast<uint32_t>(groups), 1, 1);
    return;
  }
  std::vector<uint8_t> p(static_cast<const uint8_t*>(push), static_cast<const uint8_t*>(push) + push_size_);
  const uint64_t chunk = uint64_t(limit) * local_size;
  for (uint64_t base = 0; base < count; base += chunk) {
    const uint32_t b = static_cast<uint32_t>(base);
    std::memcpy(&p[size_t(base_offset_in_push) * 4], &b, 4);
    vkCmdPushConstants(cmd, layout_, VK_SHADER_STAGE_COMPUTE_BIT, 0, push_size_, p.data());
    vkCmdDispatch(cmd, static_cast<uint32_t>((std::min<uint64_t>(chunk, count - base) + local_size - 1) / local_size), 1, 1);
  }
}

void compute_barrier(VkCommandBuffer cmd, VkPipelineStageFlags dst_stage, VkAccessFlags dst_access) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = dst_access;
  vkCmdPipelineBarrier(cmd, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT, dst_stage, 0, 1, &mb,
                       0, nullptr, 0, nullptr);
}

}  // namespace hl
