// BSDF probe runner: one compute pipeline (bsdf_probe.comp), three storage buffers, chunked dispatches.
#include "probe_bsdf.h"

#include <algorithm>
#include <cstring>
#include <fstream>

namespace hl {

namespace {

constexpr uint32_t kLocalSize = 64;           // local_size_x of bsdf_probe.comp
constexpr uint32_t kMaxGroupsPerDispatch = 16384;  // keeps each dispatch short even where the limit is larger

struct ProbePush {
  uint32_t count;  // total number of queries
  uint32_t base;   // first query of this dispatch
};

VkShaderModule read_spirv_module(Context& ctx, const std::string& dir, const std::string& name) {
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

}  // namespace

std::vector<BsdfProbeOut> probe_bsdf(Context& ctx, const std::vector<BsdfProbeIn>& queries,
                                     const std::vector<HairMaterialGpu>& materials, const std::string& dir) {
  std::vector<BsdfProbeOut> out(queries.size());
  if (queries.empty()) return out;
  if (materials.empty()) throw Error("BSDF probe needs at least one material");
  if (queries.size() > 0xFFFFFFFFull - kLocalSize) throw Error("too many BSDF probe queries for one call");
  const uint32_t n = static_cast<uint32_t>(queries.size());

  Buffer in = ctx.create_buffer(queries.size() * sizeof(BsdfProbeIn), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                MemUse::Upload, "bsdf probe in");
  ctx.upload(in, queries.data(), queries.size() * sizeof(BsdfProbeIn));
  Buffer mat = ctx.create_buffer(materials.size() * sizeof(HairMaterialGpu), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                 MemUse::Upload, "bsdf probe materials");
  ctx.upload(mat, materials.data(), materials.size() * sizeof(HairMaterialGpu));
  Buffer res = ctx.create_buffer(out.size() * sizeof(BsdfProbeOut), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                 MemUse::Readback, "bsdf probe out");

  const uint32_t bindings[3] = {B_BSDF_PROBE_IN, B_BSDF_PROBE_MATERIAL, B_BSDF_PROBE_OUT};
  const Buffer* buffers[3] = {&in, &mat, &res};
  VkDescriptorSetLayoutBinding lb[3] = {};
  for (int i = 0; i < 3; ++i)
    lb[i] = {bindings[i], VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, 1, VK_SHADER_STAGE_COMPUTE_BIT, nullptr};
  VkDescriptorSetLayoutCreateInfo li{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  li.bindingCount = 3;
  li.pBindings = lb;
  VkDescriptorSetLayout set_layout;
  VK_CHECK(vkCreateDescriptorSetLayout(ctx.device, &li, nullptr, &set_layout));

  VkPushConstantRange pcr{VK_SHADER_STAGE_COMPUTE_BIT, 0, sizeof(ProbePush)};
  VkPipelineLayoutCreateInfo pli{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  pli.setLayoutCount = 1;
  pli.pSetLayouts = &set_layout;
  pli.pushConstantRangeCount = 1;
  pli.pPushConstantRanges = &pcr;
  VkPipelineLayout layout;
  VK_CHECK(vkCreatePipelineLayout(ctx.device, &pli, nullptr, &layout));

  VkComputePipelineCreateInfo ci{VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO};
  ci.stage = {VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO};
  ci.stage.stage = VK_SHADER_STAGE_COMPUTE_BIT;
  ci.stage.module = read_spirv_module(ctx, dir, "bsdf_probe.comp");
  ci.stage.pName = "main";
  ci.layout = layout;
  VkPipeline pipe;
  VK_CHECK(vkCreateComputePipelines(ctx.device, VK_NULL_HANDLE, 1, &ci, nullptr, &pipe));
  vkDestroyShaderModule(ctx.device, ci.stage.module, nullptr);

  VkDescriptorPoolSize ps{VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, 3};
  VkDescriptorPoolCreateInfo dpi{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
  dpi.maxSets = 1;
  dpi.poolSizeCount = 1;
  dpi.pPoolSizes = &ps;
  VkDescriptorPool pool;
  VK_CHECK(vkCreateDescriptorPool(ctx.device, &dpi, nullptr, &pool));
  VkDescriptorSetAllocateInfo dai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
  dai.descriptorPool = pool;
  dai.descriptorSetCount = 1;
  dai.pSetLayouts = &set_layout;
  VkDescriptorSet set;
  VK_CHECK(vkAllocateDescriptorSets(ctx.device, &dai, &set));
  VkDescriptorBufferInfo bi[3];
  VkWriteDescriptorSet w[3] = {};
  for (int i = 0; i < 3; ++i) {
    bi[i] = {buffers[i]->buffer, 0, VK_WHOLE_SIZE};
    if (bindings[i] == B_BSDF_PROBE_MATERIAL) bi[i].range = materials.size() * sizeof(HairMaterialGpu);  // .length()
    w[i] = {VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
    w[i].dstSet = set;
    w[i].dstBinding = bindings[i];
    w[i].descriptorCount = 1;
    w[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
    w[i].pBufferInfo = &bi[i];
  }
  vkUpdateDescriptorSets(ctx.device, 3, w, 0, nullptr);

  // Chunks of whole work groups; every chunk writes a disjoint range, so no barriers are needed between them.
  uint32_t limit = ctx.info().max_compute_wg_count_x;
  if (limit == 0) limit = 65535;  // the spec minimum
  const uint32_t groups_per_chunk = std::min(limit, kMaxGroupsPerDispatch);
  const uint64_t chunk = static_cast<uint64_t>(groups_per_chunk) * kLocalSize;
  VkCommandBuffer cmd = ctx.begin_commands();
  vkCmdBindPipeline(cmd, VK_PIPELINE_BIND_POINT_COMPUTE, pipe);
  vkCmdBindDescriptorSets(cmd, VK_PIPELINE_BIND_POINT_COMPUTE, layout, 0, 1, &set, 0, nullptr);
  for (uint64_t base = 0; base < n; base += chunk) {
    const uint64_t todo = std::min<uint64_t>(chunk, n - base);
    ProbePush push{n, static_cast<uint32_t>(base)};
    vkCmdPushConstants(cmd, layout, VK_SHADER_STAGE_COMPUTE_BIT, 0, sizeof(push), &push);
    vkCmdDispatch(cmd, static_cast<uint32_t>((todo + kLocalSize - 1) / kLocalSize), 1, 1);
  }
  ctx.submit_and_wait(cmd);
  std::memcpy(out.data(), res.mapped, out.size() * sizeof(BsdfProbeOut));

  vkDestroyPipeline(ctx.device, pipe, nullptr);
  vkDestroyPipelineLayout(ctx.device, layout, nullptr);
  vkDestroyDescriptorPool(ctx.device, pool, nullptr);
  vkDestroyDescriptorSetLayout(ctx.device, set_layout, nullptr);
  ctx.destroy(in);
  ctx.destroy(mat);
  ctx.destroy(res);
  return out;
}

}  // namespace hl
