#include "probes.h"

#include <cstring>

#include "compute.h"

namespace hl {

template <class T>
static Buffer upload_array(Context& ctx, const std::vector<T>& v, const char* name) {
  Buffer b = ctx.create_buffer(v.size() * sizeof(T), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::Upload, name);
  ctx.upload(b, v.data(), v.size() * sizeof(T));
  return b;
}

std::vector<ProbeHit> probe_lss(Context& ctx, const std::vector<ProbeRay>& rays, const std::string& dir,
                                bool end_caps_none) {
  std::vector<ProbeHit> out(rays.size());
  if (rays.empty()) return out;
  Buffer in = upload_array(ctx, rays, "probe rays");
  Buffer res = ctx.create_buffer(out.size() * sizeof(ProbeHit), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::Readback, "probe hits");
  {
    ComputeKernel k(ctx, dir, "lss_probe.comp", {B_PROBE_IN, B_PROBE_OUT}, sizeof(ProbePush), 1);
    VkDescriptorSet set = k.make_set({{B_PROBE_IN, &in}, {B_PROBE_OUT, &res}});
    const ProbePush push{static_cast<uint32_t>(rays.size()), end_caps_none ? FLAG_END_CAPS_NONE : 0u, 0, 0};
    VkCommandBuffer cmd = ctx.begin_commands();
    k.dispatch(cmd, set, &push, push.count);
    ctx.submit_and_wait(cmd);
  }
  std::memcpy(out.data(), res.mapped, out.size() * sizeof(ProbeHit));
  ctx.destroy(in);
  ctx.destroy(res);
  return out;
}

std::vector<BsdfProbeOut> probe_bsdf(Context& ctx, const std::vector<BsdfProbeIn>& queries,
                                     const std::vector<HairMaterialGpu>& materials, const std::string& dir) {
  std::vector<BsdfProbeOut> out(queries.size());
  if (queries.empty()) return out;
  if (materials.empty()) throw UsageError("BSDF probe needs at least one material");
  if (queries.size() > 0xFFFFFFFFull - 64) throw UsageError("too many BSDF probe queries for one call");
  Buffer in = upload_array(ctx, queries, "bsdf probe in");
  Buffer mat = upload_array(ctx, materials, "bsdf probe materials");
  Buffer res = ctx.create_buffer(out.size() * sizeof(BsdfProbeOut), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                 MemUse::Readback, "bsdf probe out");
  {
    ComputeKernel k(ctx, dir, "bsdf_probe.comp", {B_BSDF_PROBE_IN, B_BSDF_PROBE_MATERIAL, B_BSDF_PROBE_OUT},
                    2 * sizeof(uint32_t), 1);
    VkDescriptorSet set = k.make_set({{B_BSDF_PROBE_IN, &in}, {B_BSDF_PROBE_MATERIAL, &mat}, {B_BSDF_PROBE_OUT, &res}});
    // push: {total count, first query of the dispatch}; chunks cover disjoint ranges, so no barriers between them.
    const uint32_t push[2] = {static_cast<uint32_t>(queries.size()), 0};
    VkCommandBuffer cmd = ctx.begin_commands();
    k.dispatch(cmd, set, push, push[0], 64, 1);
    ctx.submit_and_wait(cmd);
  }
  std::memcpy(out.data(), res.mapped, out.size() * sizeof(BsdfProbeOut));
  ctx.destroy(in);
  ctx.destroy(mat);
  ctx.destroy(res);
  return out;
}

std::vector<EnvProbeOut> probe_env(Context& ctx, const std::vector<EnvProbeIn>& queries, const std::vector<vec4>& texels,
                                   const std::vector<float>& marginal, uint32_t w, uint32_t h, float rotation,
                                   const std::string& dir) {
  std::vector<EnvProbeOut> out(queries.size());
  if (queries.empty()) return out;
  if (queries.size() > 0xFFFFFFFFull - 64) throw UsageError("too many environment probe queries for one call");
  Buffer in = upload_array(ctx, queries, "env probe in");
  Buffer tex = upload_array(ctx, texels, "env probe texels");
  Buffer marg = upload_array(ctx, marginal, "env probe marginal");
  Buffer res = ctx.create_buffer(out.size() * sizeof(EnvProbeOut), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                 MemUse::Readback, "env probe out");
  {
    ComputeKernel k(ctx, dir, "env_probe.comp",
                    {B_ENV_PROBE_IN, B_ENV_PROBE_TEXELS, B_ENV_PROBE_MARGINAL, B_ENV_PROBE_OUT}, sizeof(EnvProbePush), 1);
    VkDescriptorSet set = k.make_set({{B_ENV_PROBE_IN, &in}, {B_ENV_PROBE_TEXELS, &tex},
                                      {B_ENV_PROBE_MARGINAL, &marg}, {B_ENV_PROBE_OUT, &res}});
    EnvProbePush push{};
    push.size = {static_cast<uint32_t>(queries.size()), w, h, 0};
    push.params = {rotation, 0, 0, 0};
    VkCommandBuffer cmd = ctx.begin_commands();
    k.dispatch(cmd, set, &push, push.size.x, 64, 3);  // size.w (uint slot 3) gets each chunk's first query
    ctx.submit_and_wait(cmd);
  }
  std::memcpy(out.data(), res.mapped, out.size() * sizeof(EnvProbeOut));
  for (Buffer* b : {&in, &tex, &marg, &res}) ctx.destroy(*b);
  return out;
}

}  // namespace hl
