#include "renderer.h"

#include "compute.h"

#ifdef HAIRLOOK_WITH_OIIO
#include <OpenImageIO/imageio.h>
#endif

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <list>
#include <memory>
#include <set>
#include <unistd.h>

#include "lighting.h"
#include "limits.h"

namespace hl {
namespace fs = std::filesystem;

using Clock = std::chrono::steady_clock;
static double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

std::string resolve_geometry_mode(const std::string& requested, const Context& ctx) {
  if (requested == "auto") return ctx.lss_enabled() ? "lss" : "lss_emulated";
  if (requested == "lss" && !ctx.lss_enabled())
    throw NoDeviceError(
        "geometry.mode 'lss' needs native linear swept spheres (VK_NV_ray_tracing_linear_swept_spheres); device '" +
        ctx.info().name + "' does not offer them (" +
        (ctx.info().native_lss ? std::string("not enabled") : ctx.info().native_lss_reason) +
        "): use 'auto' or 'lss_emulated'");
  if (requested != "lss" && requested != "lss_emulated" && requested != "dots" && requested != "off")
    throw SceneError("geometry.mode '" + requested + "' is not one of auto, dots, lss, lss_emulated, off");
  return requested;
}

std::string resolve_path_loop(const std::string& requested, const Context& ctx, const std::string& geometry_mode) {
  if (requested != "auto" && requested != "megakernel" && requested != "wavefront")
    throw SceneError("render.path_loop '" + requested + "' is not one of auto, megakernel, wavefront");
  const DeviceInfo& d = ctx.info();
  if (requested == "wavefront" && !d.trace_rays_indirect)
    throw NoDeviceError("render.path_loop 'wavefront' needs rayTracingPipelineTraceRaysIndirect; device '" + d.name +
                        "' does not offer it: use 'auto' or 'megakernel'");
  // auto: the loop measured faster (docs/PERFORMANCE.md): wavefront on a CPU device (lavapipe, 0.84-0.90x), and on a
  // GPU for emulated LSS, whose intersection shader gains from sorted rays (H100: 0.90x); the megakernel for DOTS on
  // a GPU (H100: the wavefront loop 1.07x) and for native LSS (not measured)
  if (requested == "auto") {
    if (!d.trace_rays_indirect) return "megakernel";
    return d.type == "cpu" || geometry_mode == "lss_emulated" ? "wavefront" : "megakernel";
  }
  return requested;
}

static uint32_t geometry_of(const std::string& mode) {
  if (mode == "dots") return GEOM_DOTS;
  if (mode == "lss_emulated") return GEOM_AABB;
  if (mode == "lss") return GEOM_LSS;
  return UINT32_MAX;  // off
}

static inline VkDeviceSize align_up(VkDeviceSize v, VkDeviceSize a) { return (v + a - 1) / a * a; }

namespace {

// Timestamp queries, two per pass instance, resolved after the submit that wrote them.
struct Timer {
  Context& ctx;
  VkQueryPool pool = VK_NULL_HANDLE;
  uint32_t next = 0;
  explicit Timer(Context& c, uint32_t capacity) : ctx(c) {
    VkQueryPoolCreateInfo qi{VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO};
    qi.queryType = VK_QUERY_TYPE_TIMESTAMP;
    qi.queryCount = capacity;
    VK_CHECK(vkCreateQueryPool(ctx.device, &qi, nullptr, &pool));
  }
  ~Timer() {
    vkDeviceWaitIdle(ctx.device);  // (an exception may leave a submit running)
    vkDestroyQueryPool(ctx.device, pool, nullptr);
  }
  uint32_t begin(VkCommandBuffer cmd) {
    const uint32_t q = next;
    next += 2;
    vkCmdResetQueryPool(cmd, pool, q, 2);
    vkCmdWriteTimestamp(cmd, VK_PIPELINE_STAGE_TOP_OF_PIPE_BIT, pool, q);
    return q;
  }
  void end(VkCommandBuffer cmd, uint32_t q) { vkCmdWriteTimestamp(cmd, VK_PIPELINE_STAGE_BOTTOM_OF_PIPE_BIT, pool, q + 1); }
  double ms(uint32_t q) {
    uint64_t t[2] = {0, 0};
    VK_CHECK(vkGetQueryPoolResults(ctx.device, pool, q, 2, sizeof(t), t, sizeof(uint64_t),
                                   VK_QUERY_RESULT_64_BIT | VK_QUERY_RESULT_WAIT_BIT));
    return double(t[1] - t[0]) * ctx.info().timestamp_period_ns * 1e-6;
  }
};

// Between the wavefront loop's steps: every earlier shader or transfer write before every later read or write.
void wave_barrier(VkCommandBuffer cmd) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT |
                     VK_ACCESS_INDIRECT_COMMAND_READ_BIT;
  const VkPipelineStageFlags st = VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR | VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT |
                                  VK_PIPELINE_STAGE_TRANSFER_BIT;
  vkCmdPipelineBarrier(cmd, st, st | VK_PIPELINE_STAGE_DRAW_INDIRECT_BIT, 0, 1, &mb, 0, nullptr, 0, nullptr);
}

void barrier_rt(VkCommandBuffer cmd) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT | VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR;
  mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR;
  vkCmdPipelineBarrier(cmd,
                       VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR | VK_PIPELINE_STAGE_TRANSFER_BIT |
                           VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                       VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR, 0, 1, &mb, 0, nullptr, 0, nullptr);
}

struct RtPipeline {
  VkDescriptorSetLayout set_layout = VK_NULL_HANDLE;
  VkPipelineLayout layout = VK_NULL_HANDLE;
  VkPipeline pipeline = VK_NULL_HANDLE;
  Buffer sbt;
  VkStridedDeviceAddressRegionKHR raygen[4]{}, miss{}, hit{}, callable{};
};

// Screen rectangle (min x, min y, ~max x, ~max y, as hair_rect.comp stores it) of a groom's vertex spheres seen by
// the pinhole camera of `fp`, on the CPU for grooms that do not move on the GPU. Same bound as hair_rect.comp
// (see there): each sphere's NDC interval from the extremes of (dot(q, a) +- r |a|) / (depth +- r), one pixel of
// margin, clamped to the frame; a sphere that reaches the camera plane gives the whole frame. In double here.
void groom_screen_rect(const FrameParams& fp, const std::vector<vec4>& verts, std::array<uint32_t, 4>& rc) {
  const uint32_t w = fp.size.x, h = fp.size.y;
  const double fw = w, fh = h;
  auto d3 = [](const vec4& a, const vec4& b) { return double(a.x) * b.x + double(a.y) * b.y + double(a.z) * b.z; };
  const double r2 = d3(fp.cam_right, fp.cam_right), u2 = d3(fp.cam_up, fp.cam_up);
  const double lr = 1.0 / std::sqrt(r2), lu = 1.0 / std::sqrt(u2);
  double xlo = 1e300, xhi = -1e300, ylo = 1e300, yhi = -1e300;
  for (const vec4& p : verts) {
    const vec4 q{p.x - fp.cam_pos.x, p.y - fp.cam_pos.y, p.z - fp.cam_pos.z, 0.f};
    const double d = d3(q, fp.cam_forward);
    const double r = double(p.w) * 1.001 + 1e-6 * (std::abs(d) + std::sqrt(d3(q, q)));
    const double dn = d - r, df = d + r;
    if (!(dn > 1e-6 * std::max(1.0, std::abs(d)))) {
      rc = {0u, 0u, ~(w - 1u), ~(h - 1u)};
      return;
    }
    const double sx = d3(q, fp.cam_right) / r2, sy = d3(q, fp.cam_up) / u2, ex = r * lr, ey = r * lu;
    xlo = std::min(xlo, std::min((sx - ex) / dn, (sx - ex) / df));
    xhi = std::max(xhi, std::max((sx + ex) / dn, (sx + ex) / df));
    ylo = std::min(ylo, std::min((sy - ey) / dn, (sy - ey) / df));
    yhi = std::max(yhi, std::max((sy + ey) / dn, (sy + ey) / df));
  }
  if (verts.empty()) return;
  auto px = [](double v, double hi) { return uint32_t(std::clamp(v, 0.0, hi)); };
  rc[0] = std::min(rc[0], px(std::floor((xlo + 1.0) * 0.5 * fw) - 1.0, fw - 1.0));
  rc[1] = std::min(rc[1], px(std::floor((1.0 - yhi) * 0.5 * fh) - 1.0, fh - 1.0));
  rc[2] = std::min(rc[2], ~px(std::ceil((xhi + 1.0) * 0.5 * fw) + 1.0, fw - 1.0));
  rc[3] = std::min(rc[3], ~px(std::ceil((1.0 - ylo) * 0.5 * fh) + 1.0, fh - 1.0));
}

enum RaygenIndex : uint32_t { RG_OPAQUE_PRIMARY = 0, RG_HAIR_PRIMARY = 1, RG_PATHTRACE = 2, RG_PATHTRACE_WAVE = 3, RG_COUNT = 4 };

RtPipeline createRtPipeline(Context& ctx, const std::string& dir, bool allow_lss) {
  RtPipeline p;
  std::vector<VkDescriptorSetLayoutBinding> b(B_COUNT);
  const VkShaderStageFlags all = VK_SHADER_STAGE_RAYGEN_BIT_KHR | VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR |
                                 VK_SHADER_STAGE_MISS_BIT_KHR | VK_SHADER_STAGE_INTERSECTION_BIT_KHR;
  for (uint32_t i = 0; i < B_COUNT; ++i) {
    b[i].binding = i;
    b[i].descriptorCount = 1;
    b[i].stageFlags = all;
    b[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
  }
  b[B_TLAS].descriptorType = VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR;
  b[B_FRAME].descriptorType = VK_DESCRIPTOR_TYPE_UNIFORM_BUFFER;
  VkDescriptorSetLayoutCreateInfo li{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  li.bindingCount = B_COUNT;
  li.pBindings = b.data();
  VK_CHECK(vkCreateDescriptorSetLayout(ctx.device, &li, nullptr, &p.set_layout));
  VkPushConstantRange pcr{all, 0, sizeof(PushConstants)};
  VkPipelineLayoutCreateInfo pli{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  pli.setLayoutCount = 1;
  pli.pSetLayouts = &p.set_layout;
  pli.pushConstantRangeCount = 1;
  pli.pPushConstantRanges = &pcr;
  VK_CHECK(vkCreatePipelineLayout(ctx.device, &pli, nullptr, &p.layout));

  // Stages, in the order the shader groups below refer to them.
  enum { S_RG_OPAQUE, S_RG_HAIR, S_RG_PT, S_RG_WAVE, S_MISS_SKY, S_MISS_SHADOW, S_CH_MESH, S_CH_HAIR, S_INT_CONE,
         S_COUNT };
  const char* names[S_COUNT] = {"opaque_primary.rgen", "hair_primary.rgen", "pathtrace.rgen", "pathtrace_wave.rgen",
                                "sky.rmiss",           "shadow.rmiss",      "mesh.rchit",     "hair.rchit",
                                "round_cone.rint"};
  const VkShaderStageFlagBits stages[S_COUNT] = {
      VK_SHADER_STAGE_RAYGEN_BIT_KHR,      VK_SHADER_STAGE_RAYGEN_BIT_KHR,      VK_SHADER_STAGE_RAYGEN_BIT_KHR,
      VK_SHADER_STAGE_RAYGEN_BIT_KHR,      VK_SHADER_STAGE_MISS_BIT_KHR,        VK_SHADER_STAGE_MISS_BIT_KHR,        VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR,
      VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR, VK_SHADER_STAGE_INTERSECTION_BIT_KHR};
  std::vector<VkPipelineShaderStageCreateInfo> st(S_COUNT);
  for (int i = 0; i < S_COUNT; ++i) {
    st[i] = {VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO};
    st[i].stage = stages[i];
    st[i].module = load_shader(ctx, dir, names[i]);
    st[i].pName = "main";
  }
  auto general = [](uint32_t s) {
    VkRayTracingShaderGroupCreateInfoKHR g{VK_STRUCTURE_TYPE_RAY_TRACING_SHADER_GROUP_CREATE_INFO_KHR};
    g.type = VK_RAY_TRACING_SHADER_GROUP_TYPE_GENERAL_KHR;
    g.generalShader = s;
    g.closestHitShader = g.anyHitShader = g.intersectionShader = VK_SHADER_UNUSED_KHR;
    return g;
  };
  auto hitgroup = [](VkRayTracingShaderGroupTypeKHR type, uint32_t chit, uint32_t isect) {
    VkRayTracingShaderGroupCreateInfoKHR g{VK_STRUCTURE_TYPE_RAY_TRACING_SHADER_GROUP_CREATE_INFO_KHR};
    g.type = type;
    g.generalShader = g.anyHitShader = VK_SHADER_UNUSED_KHR;
    g.closestHitShader = chit;
    g.intersectionShader = isect;
    return g;
  };
  std::vector<VkRayTracingShaderGroupCreateInfoKHR> groups = {
      general(S_RG_OPAQUE), general(S_RG_HAIR), general(S_RG_PT), general(S_RG_WAVE), general(S_MISS_SKY),
      general(S_MISS_SHADOW),
      // hit groups, in HG_* order
      hitgroup(VK_RAY_TRACING_SHADER_GROUP_TYPE_TRIANGLES_HIT_GROUP_KHR, S_CH_MESH, VK_SHADER_UNUSED_KHR),
      hitgroup(VK_RAY_TRACING_SHADER_GROUP_TYPE_TRIANGLES_HIT_GROUP_KHR, S_CH_HAIR, VK_SHADER_UNUSED_KHR),
      hitgroup(VK_RAY_TRACING_SHADER_GROUP_TYPE_PROCEDURAL_HIT_GROUP_KHR, S_CH_HAIR, S_INT_CONE),
      // LSS hit groups are triangle hit groups with no intersection shader
      hitgroup(VK_RAY_TRACING_SHADER_GROUP_TYPE_TRIANGLES_HIT_GROUP_KHR, S_CH_HAIR, VK_SHADER_UNUSED_KHR)};
  VkRayTracingPipelineCreateInfoKHR pi{VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_CREATE_INFO_KHR};
  pi.stageCount = S_COUNT;
  pi.pStages = st.data();
  pi.groupCount = static_cast<uint32_t>(groups.size());
  pi.pGroups = groups.data();
  pi.maxPipelineRayRecursionDepth = 1;
  pi.layout = p.layout;
  VkPipelineCreateFlags2CreateInfoKHR flags2{VK_STRUCTURE_TYPE_PIPELINE_CREATE_FLAGS_2_CREATE_INFO_KHR};
  if (allow_lss) {
    flags2.flags = HL_PIPELINE_CREATE_2_ALLOW_SPHERES_AND_LSS_BIT_NV;
    pi.pNext = &flags2;
  }
  // Creation feedback (core in Vulkan 1.3): whether the driver found the pipeline in the application's cache.
  VkPipelineCreationFeedback feedback{};
  VkPipelineCreationFeedbackCreateInfo fci{VK_STRUCTURE_TYPE_PIPELINE_CREATION_FEEDBACK_CREATE_INFO};
  fci.pPipelineCreationFeedback = &feedback;
  if (ctx.pipeline_cache && ctx.info().api_version >= VK_API_VERSION_1_3) {
    fci.pNext = pi.pNext;
    pi.pNext = &fci;
  }
  VK_CHECK(ctx.vkCreateRayTracingPipelinesKHR(ctx.device, VK_NULL_HANDLE, ctx.pipeline_cache, 1, &pi, nullptr, &p.pipeline));
  if (feedback.flags & VK_PIPELINE_CREATION_FEEDBACK_VALID_BIT)
    ctx.pipeline_cache_driver_hit =
        (feedback.flags & VK_PIPELINE_CREATION_FEEDBACK_APPLICATION_PIPELINE_CACHE_HIT_BIT) ? 1 : 0;
  for (auto& s : st) vkDestroyShaderModule(ctx.device, s.module, nullptr);

  // Shader binding table. One buffer, three regions, each starting at shaderGroupBaseAlignment:
  //   raygen: four records (opaque_primary, hair_primary, pathtrace, pathtrace_wave); each trace call points its raygen region at one
  //           record (size == stride, as the spec requires);
  //   miss:   MISS_SKY, MISS_SHADOW; traceRayEXT's missIndex picks one;
  //   hit:    HG_MESH, HG_HAIR_DOTS, HG_HAIR_AABB, HG_HAIR_LSS; the instance's sbtRecordOffset picks one (one ray
  //           type: shadow rays skip closest-hit shaders but still run the round-cone intersection shader).
  // Records hold only the group handle (no inline data), so stride = handle size rounded to its alignment.
  const DeviceInfo& di = ctx.info();
  const uint32_t hsize = di.shader_group_handle_size;
  const VkDeviceSize stride = align_up(hsize, di.shader_group_handle_alignment);
  const VkDeviceSize base = di.shader_group_base_alignment;
  const uint32_t ngroups = static_cast<uint32_t>(groups.size());
  std::vector<uint8_t> handles(size_t(ngroups) * hsize);
  VK_CHECK(ctx.vkGetRayTracingShaderGroupHandlesKHR(ctx.device, p.pipeline, 0, ngroups, handles.size(), handles.data()));
  VkDeviceSize rg_off[RG_COUNT];
  for (uint32_t i = 0; i < RG_COUNT; ++i) rg_off[i] = i * align_up(stride, base);
  const VkDeviceSize miss_off = RG_COUNT * align_up(stride, base);
  const VkDeviceSize hit_off = miss_off + align_up(2 * stride, base);
  const VkDeviceSize total = hit_off + align_up(HG_COUNT * stride, base);
  std::vector<uint8_t> table(total, 0);
  for (uint32_t i = 0; i < RG_COUNT; ++i) std::memcpy(&table[rg_off[i]], &handles[size_t(i) * hsize], hsize);
  for (uint32_t i = 0; i < 2; ++i)
    std::memcpy(&table[miss_off + i * stride], &handles[size_t(RG_COUNT + i) * hsize], hsize);
  for (uint32_t i = 0; i < HG_COUNT; ++i)
    std::memcpy(&table[hit_off + i * stride], &handles[size_t(RG_COUNT + 2 + i) * hsize], hsize);
  p.sbt = ctx.create_buffer(total + base, VK_BUFFER_USAGE_SHADER_BINDING_TABLE_BIT_KHR, MemUse::GpuOnly, "SBT");
  const VkDeviceAddress sbt_base = align_up(p.sbt.address, base);
  ctx.upload(p.sbt, table.data(), table.size(), sbt_base - p.sbt.address);
  for (uint32_t i = 0; i < RG_COUNT; ++i) p.raygen[i] = {sbt_base + rg_off[i], stride, stride};
  p.miss = {sbt_base + miss_off, stride, 2 * stride};
  p.hit = {sbt_base + hit_off, stride, HG_COUNT * stride};
  return p;
}

void destroy_pipeline(Context& ctx, RtPipeline& p) {
  ctx.destroy(p.sbt);
  vkDestroyPipeline(ctx.device, p.pipeline, nullptr);
  vkDestroyPipelineLayout(ctx.device, p.layout, nullptr);
  vkDestroyDescriptorSetLayout(ctx.device, p.set_layout, nullptr);
}

// The lat-long environment map, checked before anything is allocated: a regular, non-empty image file whose
// texels fit one storage-buffer binding of `dev` (16 B each), and whose texels are all finite and >= 0 (a NaN
// texel would give NaN pixels, a negative one negative light). Every failure is bad_scene naming the file.
std::vector<vec4> load_latlong(const std::string& path, const DeviceInfo& dev, uint32_t& w, uint32_t& h) {
  const std::string what = "scene.environment.file " + path;
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (ec || !fs::exists(st)) throw SceneError(what + ": no such file");
  if (fs::is_directory(st)) throw SceneError(what + ": is a directory, not an image file");
  if (!fs::is_regular_file(st))
    throw SceneError(what + ": is not a regular file (a device, FIFO or socket); the map must be an image file");
  const auto size = fs::file_size(path, ec);
  if (ec || size == 0) throw SceneError(what + ": the file is empty");
#ifndef HAIRLOOK_WITH_OIIO
  (void)dev, (void)w, (void)h;
  throw Error(what + ": this hairpt was built without OpenImageIO (lat-long maps need it)");
#else
  auto in = OIIO::ImageInput::open(path);
  if (!in) throw SceneError(what + ": not an image hairpt can read: " + OIIO::geterror());
  const OIIO::ImageSpec& spec = in->spec();
  if (spec.width <= 0 || spec.height <= 0 || spec.nchannels <= 0 || spec.depth > 1 || spec.deep)
    throw SceneError(what + ": not a flat 2D image (" + std::to_string(spec.width) + " x " + std::to_string(spec.height) +
                     " x " + std::to_string(spec.depth) + ", " + std::to_string(spec.nchannels) + " channels" +
                     (spec.deep ? ", deep" : "") + ")");
  const uint64_t texels = uint64_t(spec.width) * uint64_t(spec.height);
  const std::string dims = std::to_string(spec.width) + " x " + std::to_string(spec.height);
  require_binding("the environment map " + path + " (" + dims + " texels x 16 B)", texels * sizeof(vec4), dev,
                  "use a smaller map (" + std::to_string(max_binding_bytes(dev) / sizeof(vec4)) + " texels at most)");
  w = static_cast<uint32_t>(spec.width);
  h = static_cast<uint32_t>(spec.height);
  const int nc = std::min(spec.nchannels, 3);  // only rgb is read (a grey map: its one channel)
  std::vector<float> px(size_t(texels) * nc);
  if (!in->read_image(0, 0, 0, nc, OIIO::TypeDesc::FLOAT, px.data()))
    throw SceneError(what + ": cannot decode the " + dims + " image: " + in->geterror());
  std::vector<vec4> out(static_cast<size_t>(texels));
  for (size_t i = 0; i < out.size(); ++i) {
    const float* p = &px[i * nc];
    for (int c = 0; c < nc; ++c)
      if (!std::isfinite(p[c]) || p[c] < 0.f) {
        char v[32];
        std::snprintf(v, sizeof v, "%g", double(p[c]));
        throw SceneError(what + ": texel (x " + std::to_string(i % w) + ", y " + std::to_string(i / w) + ") channel " +
                         std::string(1, "RGB"[c]) + " is " + v + "; an environment map must be finite and >= 0 " +
                         "(it is radiance)");
      }
    out[i] = {p[0], nc > 1 ? p[1] : p[0], nc > 2 ? p[2] : p[0], 0.f};
  }
  return out;
#endif
}

// What one render allocates for its frame, destroyed in reverse order when the render ends, normally or by an
// exception (the device idle first): a long-lived renderer must not leak a buffer per failed job.
class DeletionQueue {
 public:
  explicit DeletionQueue(Context& ctx) : ctx_(ctx) {}
  ~DeletionQueue() { flush(); }
  DeletionQueue(const DeletionQueue&) = delete;
  DeletionQueue& operator=(const DeletionQueue&) = delete;
  // Takes ownership of `b`; the copy returned is the caller's to use (never to destroy).
  Buffer own(Buffer b) {
    Buffer copy = b;
    fns_.push_back([this, b]() mutable { ctx_.destroy(b); });
    return copy;
  }
  template <class F>
  void push(F&& f) { fns_.emplace_back(std::forward<F>(f)); }
  void flush() {
    if (fns_.empty()) return;
    vkDeviceWaitIdle(ctx_.device);
    for (auto it = fns_.rbegin(); it != fns_.rend(); ++it) (*it)();
    fns_.clear();
  }

 private:
  Context& ctx_;
  std::vector<std::function<void()>> fns_;
};

void check_cancel(const std::atomic<bool>* cancel, const char* where) {
  if (cancel && cancel->load()) throw CancelledError(std::string("render cancelled ") + where);
}

// A synthetic scene for Renderer::warm_up: one strand of two segments in front of the camera and one triangle
// behind it, 8 x 8 pixels, 1 spp, the visibility AOVs on, so that every pipeline a job of `mode` and `loop` uses
// runs once.
Scene warm_up_scene(const std::string& mode, const std::string& loop) {
  Scene s;
  s.job = nlohmann::json::object();
  s.width = s.height = 8;
  s.spp = s.spp_per_batch = 1;
  s.max_bounces = 2, s.max_opaque_bounces = 1;
  s.cam_pos = {0, 0, 0}, s.cam_forward = {0, 0, -1}, s.cam_right = {0.5f, 0, 0}, s.cam_up = {0, 0.5f, 0};
  s.env_type = "uniform";
  s.env_radiance = {1, 1, 1};
  s.aovs = {"N", "Z", "albedo"};
  s.geometry_mode = mode;
  s.path_loop = loop;
  GroomData g;
  g.name = g.source = "warm-up";
  g.strands = g.strands_in = 1, g.segments = g.segments_in = g.segments_emitted = 2;
  g.vertices = {{-0.2f, 0, -2, 0.02f}, {0, 0, -2, 0.02f}, {0.2f, 0, -2, 0.02f}};
  g.tangents = {{1, 0, 0, 0}, {1, 0, 0, 0.5f}, {1, 0, 0, 1}};
  g.segs = {{0, 0, 0, 0}, {1, 0, 0, 1}};
  g.max_radius = 0.02f;
  g.model = "chiang";
  g.material.sigma_a = {0.5f, 0.8f, 1.2f, 0};
  g.material.rough = {0.3f, 0.3f, 0.035f, 1.55f};
  g.material.lobe_mult = {1, 1, 1, 0};
  g.material.model = {HAIR_MODEL_CHIANG, 0, 0, 0};
  g.lod = nlohmann::json::object();
  s.grooms.push_back(g);
  MeshData m;
  m.name = "warm-up";
  m.positions = {{-1, -1, -3, 1}, {1, -1, -3, 1}, {0, 1, -3, 1}};
  m.normals = {{0, 0, 1, 0}, {0, 0, 1, 0}, {0, 0, 1, 0}};
  m.indices = {0, 1, 2};
  m.albedo = {0.5f, 0.5f, 0.5f, 0};
  s.meshes.push_back(m);
  return s;
}

}  // namespace

// A prepared scene's geometry on the device: its buffers and acceleration structures, and what building them
// measured (reported again by every render that uses them).
struct CachedScene {
  explicit CachedScene(Context& c) : ctx(c) {}
  ~CachedScene() {
    vkDeviceWaitIdle(ctx.device);
    destroy_gpu_scene(ctx, gpu);
  }
  CachedScene(const CachedScene&) = delete;
  CachedScene& operator=(const CachedScene&) = delete;
  Context& ctx;
  std::string key;  // empty: not cacheable
  GpuScene gpu;
  uint64_t bytes = 0;  // device and host memory it holds
  std::map<std::string, double> timings_ms, memory_bytes, counts;
  std::vector<std::string> skipped;
};

struct Renderer::Impl {
  Impl(Context& c, std::string dir, uint64_t budget) : ctx(c), shader_dir(std::move(dir)), cache_budget(budget) {}
  ~Impl() {
    if (ctx.device) vkDeviceWaitIdle(ctx.device);
    scenes.clear();
    drop_env();
    kernels.clear();
    if (pipeline) destroy_pipeline(ctx, *pipeline);
  }
  Context& ctx;
  std::string shader_dir;
  uint64_t cache_budget;                    // bytes of cached scenes at most; 0: no cache
  std::unique_ptr<RtPipeline> pipeline;     // created on first use
  std::set<std::string> warmed;             // "loop|mode" pairs whose first trace (the driver's compile) has run
  std::map<std::string, std::unique_ptr<ComputeKernel>> kernels;  // the frame's compute kernels, by shader
  std::list<std::unique_ptr<CachedScene>> scenes;                 // most recently used first
  uint64_t cached_bytes = 0, hits = 0, misses = 0, evictions = 0, renders = 0;

  RenderResult render(const Scene& scene, const ProgressFn& progress, const std::atomic<bool>* cancel,
                      const PreviewRequest* preview);
  ComputeKernel& kernel(const std::string& name, const std::vector<uint32_t>& bindings, uint32_t push_size,
                        uint32_t sets, bool& created);
  CachedScene& acquire_scene(const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry,
                             bool hair_in_bvh, RenderResult& res, std::unique_ptr<CachedScene>& uncached);
  void build_scene(const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry, bool hair_in_bvh,
                   CachedScene& cs);
  // The last lat-long map a render loaded, with its sampling distribution, under its path, size and mtime: a
  // wedge or turntable under one map decodes it and builds its CDFs once (held only by a renderer with a cache).
  struct EnvEntry {
    std::string key;
    uint32_t w = 0, h = 0;
    std::vector<vec4> texels;
    EnvDistribution dist;
    Buffer gpu_texels, gpu_marginal;  // its device copies, uploaded by the first render that uses the entry
  };
  std::unique_ptr<EnvEntry> env_cache;
  void drop_env() {  // (the device idle: no render uses it)
    if (!env_cache) return;
    ctx.destroy(env_cache->gpu_texels);
    ctx.destroy(env_cache->gpu_marginal);
    env_cache.reset();
  }
  void evict_until(uint64_t room);
  nlohmann::json cache_json() const {
    nlohmann::json keys = nlohmann::json::array();
    for (auto& c : scenes) keys.push_back({{"key", c->key}, {"bytes", c->bytes}});
    return {{"entries", scenes.size()}, {"bytes", cached_bytes}, {"budget_bytes", cache_budget}, {"hits", hits},
            {"misses", misses}, {"evictions", evictions}, {"renders", renders}, {"scenes", keys}};
  }
};

ComputeKernel& Renderer::Impl::kernel(const std::string& name, const std::vector<uint32_t>& bindings,
                                      uint32_t push_size, uint32_t sets, bool& created) {
  auto it = kernels.find(name);
  if (it != kernels.end() && it->second->max_sets() >= sets) return *it->second;
  if (it != kernels.end()) kernels.erase(it);
  created = true;
  auto k = std::make_unique<ComputeKernel>(ctx, shader_dir, name, bindings, push_size, std::max<uint32_t>(sets, 8));
  return *(kernels[name] = std::move(k));
}

void Renderer::Impl::evict_until(uint64_t room) {
  while (!scenes.empty() && cached_bytes + room > cache_budget) {
    cached_bytes -= std::min(cached_bytes, scenes.back()->bytes);
    scenes.pop_back();
    ++evictions;
  }
}

// Everything a render builds from the scene's geometry: the uploads, skinning, the BLAS inputs, the BLAS (compacted
// where that makes them smaller) and the TLAS.
void Renderer::Impl::build_scene(const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry,
                                 bool hair_in_bvh, CachedScene& cs) {
  GpuScene& gpu = cs.gpu;
  auto t0 = Clock::now();
  upload_scene(ctx, scene, lights, hair_in_bvh ? geometry : UINT32_MAX, gpu);
  cs.timings_ms["upload"] = ms_since(t0);
  Timer timer(ctx, 16);
  BlasInputs keep, keep_tlas;
  std::vector<AccelStruct> uncompacted;  // the originals of compacted copies
  bool created = false;
  keep.provide = [&](const std::string& name, const std::vector<uint32_t>& bindings, uint32_t push_size,
                     uint32_t sets) -> ComputeKernel& { return kernel(name, bindings, push_size, sets, created); };
  DeletionQueue dq(ctx);  // the build inputs, whatever happens
  dq.push([&]() {
    for (auto& b : keep.buffers) ctx.destroy(b);
    for (auto& b : keep_tlas.buffers) ctx.destroy(b);
    keep.kernels.clear();
    for (AccelStruct& a : uncompacted) destroy_as(ctx, a);
  });
  VkCommandBuffer cmd = ctx.begin_commands();
  const uint32_t q_skin = timer.begin(cmd);
  const bool skinned = record_skinning(ctx, scene, gpu, cmd, shader_dir, keep);
  timer.end(cmd, q_skin);
  const uint32_t q_geom = timer.begin(cmd);
  record_hair_geometry(ctx, scene, gpu, cmd, shader_dir, keep);
  timer.end(cmd, q_geom);
  const uint32_t q_blas = timer.begin(cmd);
  createBottomLevelAS(ctx, scene, gpu, cmd, keep);
  timer.end(cmd, q_blas);
  // Compaction: the compacted size of every BLAS, then a compacted copy of those it makes smaller (lavapipe's
  // compacted size is its build size, so there it copies nothing), then the TLAS over the final BLAS.
  VkQueryPool size_pool = VK_NULL_HANDLE;
  {
    VkQueryPoolCreateInfo qi{VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO};
    qi.queryType = VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR;
    qi.queryCount = static_cast<uint32_t>(std::max<size_t>(1, gpu.hair_blas.size() + gpu.mesh_blas.size()));
    VK_CHECK(vkCreateQueryPool(ctx.device, &qi, nullptr, &size_pool));
  }
  dq.push([&ctx = ctx, size_pool]() { vkDestroyQueryPool(ctx.device, size_pool, nullptr); });
  const uint32_t n_size_queries = record_blas_size_queries(ctx, gpu, cmd, size_pool);
  t0 = Clock::now();
  ctx.submit_and_wait(cmd);
  std::vector<uint64_t> compact_sizes(n_size_queries, 0);
  if (n_size_queries)
    VK_CHECK(vkGetQueryPoolResults(ctx.device, size_pool, 0, n_size_queries, compact_sizes.size() * sizeof(uint64_t),
                                   compact_sizes.data(), sizeof(uint64_t),
                                   VK_QUERY_RESULT_64_BIT | VK_QUERY_RESULT_WAIT_BIT));
  // The BLAS builds have run: their shared scratch, the LSS index buffers and the compute inputs are freed before
  // the compaction copies and the TLAS allocate.
  for (auto& b : keep.buffers) ctx.destroy(b);
  keep.buffers.clear();
  keep.kernels.clear();
  const char* force_env = std::getenv("HAIRPT_FORCE_BLAS_COMPACTION");  // tests: copy even when not smaller
  cmd = ctx.begin_commands();
  const uint32_t q_compact = timer.begin(cmd);
  const uint32_t copies = record_blas_compaction(ctx, gpu, cmd, compact_sizes, force_env && *force_env == '1',
                                                 uncompacted);
  timer.end(cmd, q_compact);
  uint32_t q_tlas = timer.begin(cmd);
  createTopLevelAS(ctx, gpu, cmd, keep_tlas);
  timer.end(cmd, q_tlas);
  ctx.submit_and_wait(cmd);
  cs.timings_ms["as_build_wall"] = ms_since(t0);
  cs.counts["blas_compacted"] = double(copies);
  cs.timings_ms["blas_compact"] = copies ? timer.ms(q_compact) : 0.0;
  cs.timings_ms["blas_build"] = timer.ms(q_blas);
  cs.timings_ms["skinning"] = skinned ? timer.ms(q_skin) : 0.0;
  cs.timings_ms["hair_geometry"] = timer.ms(q_geom);
  if (!skinned) cs.skipped.push_back("skinning (no groom is bound to a mesh)");
  cs.timings_ms["tlas_build"] = timer.ms(q_tlas);

  double hair_blas = 0, mesh_blas = 0, hair_blas_build = 0;
  for (auto& a : gpu.hair_blas) hair_blas += double(a.size), hair_blas_build += double(a.build_size);
  cs.memory_bytes["hair_blas_build"] = hair_blas_build;  // before compaction (the build-size query)
  for (auto& a : gpu.mesh_blas) mesh_blas += double(a.size);
  cs.memory_bytes["hair_blas"] = hair_blas;
  cs.memory_bytes["mesh_blas"] = mesh_blas;
  cs.memory_bytes["tlas"] = double(gpu.tlas.size);
  cs.memory_bytes["scratch_peak"] = double(gpu.scratch_peak);
  cs.counts["scratch_buffers"] = double(gpu.scratch_buffers);
  cs.counts["upload_submits"] = double(gpu.upload_submits);
  cs.memory_bytes["scratch_saved"] = double(gpu.scratch_shared);  // what a scratch buffer per build would add
  cs.memory_bytes["hair_build_input"] = double(gpu.input_bytes_hair);
  cs.counts["hair_blas"] = double(gpu.hair_blas.size());
  double hair_prims = 0;  // BLAS primitives of the hair: boxes, DOTS triangles or native LSS segments (live only)
  for (auto& a : gpu.hair_blas) hair_prims += double(a.primitives);
  cs.counts["hair_blas_primitives"] = hair_prims;
}

// The scene's geometry on the device: the cached entry of its key (the shading tables re-uploaded for this job), or
// built now, and kept when the cache has room (else owned by `uncached` for this render only).
CachedScene& Renderer::Impl::acquire_scene(const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry,
                                           bool hair_in_bvh, RenderResult& res,
                                           std::unique_ptr<CachedScene>& uncached) {
  const std::string key = scene.geometry_key.empty() || cache_budget == 0
                              ? std::string()
                              : scene.geometry_key + "|" + res.geometry_mode + "|" + scene.end_caps +
                                    (hair_in_bvh ? "" : "|no-hair");
  CachedScene* cs = nullptr;
  bool hit = false;
  for (auto it = scenes.begin(); !key.empty() && it != scenes.end(); ++it)
    if ((*it)->key == key) {
      scenes.splice(scenes.begin(), scenes, it);  // most recently used
      cs = scenes.front().get();
      hit = true;
      break;
    }
  if (hit) {
    ++hits;
    const auto t0 = Clock::now();
    upload_shading(ctx, scene, lights, hair_in_bvh && geometry != UINT32_MAX, cs->gpu);
    res.timings_ms["shading_upload"] = ms_since(t0);
    res.skipped.push_back("upload and acceleration-structure builds (geometry cache hit; timings_ms of the builds are "
                          "those measured when this geometry was built)");
  } else {
    ++misses;
    auto fresh = std::make_unique<CachedScene>(ctx);
    fresh->key = key;
    const uint64_t before = ctx.bytes_now();
    try {
      build_scene(scene, lights, geometry, hair_in_bvh, *fresh);
    } catch (const Error& e) {
      if (e.kind != ErrorKind::OutOfMemory || scenes.empty()) throw;
      fresh.reset();  // out of memory with other scenes cached: drop them and build once more
      evict_until(cache_budget + 1);
      fresh = std::make_unique<CachedScene>(ctx);
      fresh->key = key;
      build_scene(scene, lights, geometry, hair_in_bvh, *fresh);
    }
    fresh->bytes = ctx.bytes_now() > before ? ctx.bytes_now() - before : 0;
    if (!key.empty() && fresh->bytes <= cache_budget) {
      evict_until(fresh->bytes);
      cached_bytes += fresh->bytes;
      scenes.push_front(std::move(fresh));
      cs = scenes.front().get();
    } else {
      uncached = std::move(fresh);
      cs = uncached.get();
    }
  }
  for (auto& [k, v] : cs->timings_ms) res.timings_ms[k] = v;
  for (auto& [k, v] : cs->memory_bytes) res.memory_bytes[k] = v;
  for (auto& [k, v] : cs->counts) res.counts[k] = v;
  for (auto& sk : cs->skipped) res.skipped.push_back(sk);
  const double blas_bytes = cs->memory_bytes["hair_blas"] + cs->memory_bytes["mesh_blas"] + cs->memory_bytes["tlas"];
  const nlohmann::json stored = uncached ? nlohmann::json(false) : nlohmann::json(true);
  std::string why;
  if (cache_budget == 0) why = "no scene cache (one-shot hairpt render)";
  else if (scene.geometry_key.empty()) why = "the prepared scene has no geometry_key";
  else if (uncached) why = "larger than the scene cache's budget";
  res.cache["geometry"] = {{"hit", hit}, {"key", scene.geometry_key}, {"bytes", cs->bytes}, {"stored", stored},
                           {"saved_ms", hit ? cs->timings_ms["upload"] + cs->timings_ms["as_build_wall"] : 0.0}};
  if (!why.empty()) res.cache["geometry"]["not_stored"] = why;
  res.cache["blas"] = {{"hit", hit}, {"bytes", blas_bytes}, {"build_ms", cs->timings_ms["blas_build"]}};
  res.cache["scenes"] = {{"entries", scenes.size()}, {"bytes", cached_bytes}, {"budget_bytes", cache_budget}};
  return *cs;
}

Renderer::Renderer(Context& ctx, std::string shader_dir, uint64_t scene_cache_bytes)
    : impl_(std::make_unique<Impl>(ctx, std::move(shader_dir), scene_cache_bytes)) {}
Renderer::~Renderer() = default;

RenderResult Renderer::render(const Scene& scene, const ProgressFn& progress, const std::atomic<bool>* cancel,
                              const PreviewRequest* preview) {
  return impl_->render(scene, progress, cancel, preview);
}

nlohmann::json Renderer::cache_json() const { return impl_->cache_json(); }

void Renderer::clear_cache() {
  vkDeviceWaitIdle(impl_->ctx.device);
  impl_->evict_until(impl_->cache_budget + 1);
  impl_->drop_env();
}

nlohmann::json Renderer::warm_up() {
  nlohmann::json runs = nlohmann::json::array();
  std::vector<std::string> modes = {"dots", "lss_emulated"};
  if (impl_->ctx.lss_enabled()) modes.push_back("lss");
  std::vector<std::string> loops = {"megakernel"};
  if (impl_->ctx.info().trace_rays_indirect) loops.push_back("wavefront");
  for (const std::string& loop : loops)
    for (const std::string& mode : modes) {
      const auto t0 = Clock::now();
      impl_->render(warm_up_scene(mode, loop), nullptr, nullptr, nullptr);
      runs.push_back({{"geometry_mode", mode}, {"path_loop", loop}, {"ms", ms_since(t0)}});
    }
  impl_->renders -= runs.size();  // (the built-in scenes have no geometry_key: misses, not counted)
  impl_->misses -= runs.size();
  return runs;
}

std::vector<vec4> load_latlong_map(const std::string& path, const DeviceInfo& dev, uint32_t& w, uint32_t& h) {
  return load_latlong(path, dev, w, h);
}

RenderResult render(Context& ctx, const Scene& scene, const std::string& shader_dir, const ProgressFn& progress,
                    const PreviewRequest* preview) {
  Renderer r(ctx, shader_dir, 0);
  return r.render(scene, progress, nullptr, preview);
}

RenderResult Renderer::Impl::render(const Scene& scene, const ProgressFn& progress, const std::atomic<bool>* cancel,
                                    const PreviewRequest* preview) {
  const auto t_total = Clock::now();
  ++renders;
  ctx.reset_peaks();
  const double compute_ms0 = ctx.compute_pipeline_ms;
  for (auto& [name, k] : kernels) k->reset_sets();
  bool created_pipelines = false;
  std::unique_ptr<CachedScene> uncached;  // this render's own geometry when it is not cached
  DeletionQueue dq(ctx);  // the frame's buffers and pools (destroyed before anything declared above, device idle)
  RenderResult res;
  res.width = scene.width;
  res.height = scene.height;
  res.spp = scene.spp;
  res.geometry_mode = resolve_geometry_mode(scene.geometry_mode, ctx);
  const uint32_t geometry = geometry_of(res.geometry_mode);
  const bool hair_in_bvh = geometry != UINT32_MAX && !scene.grooms.empty();
  const bool has_meshes = !scene.meshes.empty();
  const size_t npix = size_t(scene.width) * scene.height;
  const bool want_aov_accum = scene.wants_aov("albedo") || scene.wants_aov("specular_albedo") ||
                              scene.wants_aov("roughness") || scene.wants_aov("normal_mean");
  // The visibility passes only feed the N, Z and hair id AOVs (path tracing traces its own jittered camera rays).
  const bool want_vis = scene.wants_aov("N") || scene.wants_aov("Z") || scene.wants_aov("hair.primitive_id") ||
                        scene.wants_aov("hair.model_id");
  // render.adaptive: each pixel's even-sample sum and count (AdaptivePixel), checked after every batch
  const bool adaptive = scene.adaptive_threshold >= 0.f;

  // ---- what the frame needs, before anything is allocated (limits.h) ----------------------------------
  // The environment map first (its file, its size against the binding limit, its texels), then the frame: its
  // per-pixel buffers in tiles of rows within the device's binding, allocation and dispatch limits, and the memory
  // of all of them against the device's and the host's. The scene's own arrays are checked as they are uploaded.
  uint32_t env_w = 0, env_h = 0;
  std::vector<vec4> env_own;             // this render's map when it is not cached
  const std::vector<vec4>* env_texels = &env_own;
  const EnvDistribution* env_dist = nullptr;
  EnvDistribution env_own_dist;
  if (scene.env_type == "latlong") {
    std::error_code ec;
    const auto mtime = fs::last_write_time(scene.env_file, ec);
    const auto fsize = fs::file_size(scene.env_file, ec);
    const std::string key = ec ? std::string() : scene.env_file + "|" + std::to_string(fsize) + "|" +
                                                     std::to_string(mtime.time_since_epoch().count());
    if (!key.empty() && env_cache && env_cache->key == key) {
      res.skipped.push_back("environment map decode and CDF build (kept by the warm renderer)");
    } else {
      std::vector<vec4> px = load_latlong(scene.env_file, ctx.info(), env_w, env_h);
      EnvDistribution d = build_env_distribution(px, env_w, env_h);
      res.timings_ms["env_cdf_build"] = d.build_ms;
      vkDeviceWaitIdle(ctx.device);
      drop_env();
      if (cache_budget > 0 && !key.empty() && px.size() * sizeof(vec4) <= cache_budget) {
        env_cache = std::make_unique<EnvEntry>(EnvEntry{key, env_w, env_h, std::move(px), std::move(d), {}, {}});
      } else {
        env_own = std::move(px);
        env_own_dist = std::move(d);
        env_dist = &env_own_dist;
      }
    }
    if (!env_dist) {
      env_texels = &env_cache->texels;
      env_dist = &env_cache->dist;
      env_w = env_cache->w, env_h = env_cache->h;
    }
  }
  const std::vector<vec4>& env_px = *env_texels;
  std::vector<PerPixelBuffer> frame_bufs = {{"accumulation", uint32_t(sizeof(vec4))}};
  if (adaptive) frame_bufs.push_back({"adaptive sampling", uint32_t(sizeof(AdaptivePixel))});
  if (want_aov_accum) frame_bufs.push_back({"first-hit AOV", uint32_t(sizeof(AovAccum))});
  if (want_vis) frame_bufs.push_back({"visibility", uint32_t(sizeof(Visibility))});
  // The wavefront loop keeps one PathState, one key and one place in the order per path of a wave: the samples of
  // a batch in chunks of at most 2^22 paths (a frame of more pixels: one sample per chunk), buffers per tile.
  const char* loop_env = std::getenv("HAIRPT_PATH_LOOP");  // A/B runs of one prepared scene
  const std::string path_loop_req = loop_env && *loop_env ? std::string(loop_env) : scene.path_loop;
  bool wavefront = resolve_path_loop(path_loop_req, ctx, res.geometry_mode) == "wavefront";
  uint64_t wave_max_slots = uint64_t(1) << 22;
  if (const char* v = std::getenv("HAIRPT_TEST_WAVE_SLOTS"); v && *v) {  // tests: smaller chunks (never larger)
    char* end = nullptr;
    const unsigned long long x = std::strtoull(v, &end, 10);
    if (*end || x == 0) throw UsageError(std::string("HAIRPT_TEST_WAVE_SLOTS must be a positive integer (got '") + v + "')");
    wave_max_slots = std::min<uint64_t>(wave_max_slots, x);
  }
  // (a tile's pixels are within the launch limit already, plan_frame; a chunk of several samples must be too)
  if (ctx.info().max_ray_dispatch_invocation_count)
    wave_max_slots = std::min<uint64_t>(wave_max_slots, ctx.info().max_ray_dispatch_invocation_count);
  const uint64_t wave_bytes = sizeof(PathState) + 2 * sizeof(uint32_t);  // per path: state, key, place in the order
  // samples per chunk: within the slot cap, and a row of the tile's states within one binding
  uint64_t chunk_fit = std::min<uint64_t>(scene.spp_per_batch, std::max<uint64_t>(1, wave_max_slots / npix));
  chunk_fit = std::min<uint64_t>(chunk_fit, max_binding_bytes(ctx.info()) / (uint64_t(scene.width) * wave_bytes));
  uint64_t scene_bytes = env_px.size() * sizeof(vec4) + (env_dist ? env_dist->marginal.size() * sizeof(float) : 0);
  for (const GroomData& g : scene.grooms)
    scene_bytes += g.vertices.size() * 2 * sizeof(vec4) + g.segs.size() * sizeof(SegmentRef);
  for (const MeshData& m : scene.meshes)
    scene_bytes += (m.positions.size() + m.normals.size()) * sizeof(vec4) + m.indices.size() * sizeof(uint32_t);
  auto plan_for = [&](bool wave) {
    std::vector<PerPixelBuffer> device_bufs = frame_bufs;
    if (wave) device_bufs.push_back({"wavefront path-state", uint32_t(std::max<uint64_t>(1, chunk_fit) * wave_bytes)});
    FramePlan pl = plan_frame(scene.width, scene.height, device_bufs, frame_bufs, ctx.info());
    check_frame_memory(scene.width, scene.height, pl, scene_bytes, ctx.info());
    return pl;
  };
  FramePlan plan;
  if (wavefront && path_loop_req == "auto") {
    // auto: the megakernel where the wavefront loop's state would not fit (a binding, the memory)
    try {
      if (chunk_fit == 0) throw SceneError("no room");
      plan = plan_for(true);
    } catch (const Error&) {
      wavefront = false;
      res.skipped.push_back("wavefront path loop (its path states do not fit this device's limits; megakernel)");
    }
  }
  if (!wavefront || path_loop_req != "auto") plan = plan_for(wavefront);
  res.path_loop = wavefront ? "wavefront" : "megakernel";
  const uint32_t wave_chunk = wavefront ? uint32_t(std::max<uint64_t>(1, chunk_fit)) : 0;
  // a path makes at most max(bounce limits) + 1 vertices: the wavefront loop's launches per chunk
  // (BSDF sampling alone traces one more ray from the last vertex, for the light it finds: path_vertex.glsl)
  const uint32_t wave_depths = std::max(scene.max_bounces, scene.max_opaque_bounces) + 1 +
                               (scene.light_sampling == LIGHT_SAMPLING_BSDF ? 1 : 0);
  const size_t ntiles = plan.tiles.size();
  res.counts["frame_tiles"] = double(ntiles);
  res.frame_rows_per_tile = plan.rows_per_tile;
  res.frame_tiles_limited_by = plan.limited_by;

  // The path-tracing batches (first sample, samples): spp_per_batch each; with previews asked for, a first batch of
  // one sample, so that the first preview comes after one sample's time (each sample's random numbers depend on
  // its index only, so the batching changes no sample, only the order in which batch sums are added).
  std::vector<std::pair<uint32_t, uint32_t>> batch_plan;
  {
    uint32_t at = 0;
    if (preview && !preview->path.empty() && scene.spp_per_batch > 1 && scene.spp > 1) batch_plan.push_back({0, 1}), at = 1;
    for (; at < scene.spp; at += std::min(scene.spp_per_batch, scene.spp - at))
      batch_plan.push_back({at, std::min(scene.spp_per_batch, scene.spp - at)});
  }
  const uint32_t batches = static_cast<uint32_t>(batch_plan.size());
  Timer timer(ctx, static_cast<uint32_t>(16 + 2 * batches + 4 * ntiles));

  // ---- the scene's bounds and the lights' selection probabilities -------------------------------------------
  // The bounds in render space: the wavefront loop's sort key cells (a point outside is clamped), and the radius
  // of the disc through which directional lights and the environment send their power (light selection).
  float bounds_lo[3] = {1e30f, 1e30f, 1e30f}, bounds_hi[3] = {-1e30f, -1e30f, -1e30f}, bounds_scale[3];
  {
    auto grow = [&](const vec4& v) {
      const float c[3] = {v.x, v.y, v.z};
      for (int k = 0; k < 3; ++k)
        if (std::isfinite(c[k])) bounds_lo[k] = std::min(bounds_lo[k], c[k]), bounds_hi[k] = std::max(bounds_hi[k], c[k]);
    };
    for (const GroomData& g : scene.grooms)
      for (const vec4& v : g.vertices) grow(v);
    for (const MeshData& m : scene.meshes)
      for (const vec4& v : m.positions) grow(v);
    for (int k = 0; k < 3; ++k) {
      if (bounds_lo[k] > bounds_hi[k]) bounds_lo[k] = bounds_hi[k] = 0.f;
      const float ext = bounds_hi[k] - bounds_lo[k];
      bounds_scale[k] = ext > 0.f ? 1.f / ext : 1.f;
    }
  }
  double scene_radius = 0.0;
  for (int k = 0; k < 3; ++k) scene_radius += 0.25 * double(bounds_hi[k] - bounds_lo[k]) * (bounds_hi[k] - bounds_lo[k]);
  scene_radius = std::max(std::sqrt(scene_radius), 1e-6);
  std::vector<LightGpu> lights = scene.lights;
  const bool env_sampling = env_dist && !env_dist->marginal.empty();
  if (scene.env_type != "latlong") res.skipped.push_back("environment importance sampling (no lat-long map)");
  else if (!env_sampling) res.skipped.push_back("environment importance sampling (the map is black)");
  const float env_select = assign_light_selection(
      lights, env_sampling ? environment_power(*env_dist, scene.env_radiance.data(), scene_radius) : 0.0, scene_radius);
  bool area_lights = false;
  for (const LightGpu& l : lights)
    area_lights |= l.info.x == LIGHT_RECT || (l.info.x == LIGHT_SPHERE && l.position.w > 0.f) ||
                   (l.info.x == LIGHT_DIRECTIONAL && l.direction.w < 1.f);
  if (!area_lights) res.skipped.push_back("light hit tests (no sphere, rect or wide directional light)");
  res.counts["lights"] = double(lights.size());
  if (env_dist) {
    res.memory_bytes["env_map"] = double(env_px.size() * sizeof(vec4) + env_dist->marginal.size() * sizeof(float));
    res.counts["env_texels"] = double(env_px.size());
  }

  // ---- acceleration structures: built, or the cached ones of this geometry ------------------------------
  check_cancel(cancel, "before the acceleration structures");
  dq.push([&uncached]() { uncached.reset(); });
  GpuScene& gpu = acquire_scene(scene, lights, geometry, hair_in_bvh, res, uncached).gpu;
  auto t0 = Clock::now();
  double strands = 0, segments = 0, strands_in = 0, segments_in = 0;
  for (auto& g : scene.grooms) {
    strands_in += g.strands_in, segments_in += g.segments_in;
    if (hair_in_bvh) strands += g.strands, segments += g.segments;
  }
  res.counts["strands"] = strands;
  res.counts["segments"] = segments;
  res.counts["strands_in"] = strands_in;
  res.counts["segments_in"] = segments_in;
  res.counts["grooms"] = double(scene.grooms.size());
  res.counts["meshes"] = double(scene.meshes.size());
  res.memory_bytes["hair_blas_per_segment"] = segments > 0 ? res.memory_bytes["hair_blas"] / segments : 0;
  if (!hair_in_bvh) res.skipped.push_back("hair BLAS (geometry.mode off or no grooms)");
  if (!has_meshes) res.skipped.push_back("mesh BLAS and opaque_primary (no meshes)");

  // ---- frame buffers ----------------------------------------------------------------------------------
  // Frame buffers live in device memory (written every batch) and are copied back once at the end: one set per
  // tile of rows (plan_frame), each within one binding and one allocation; a frame within the limits is one tile.
  struct Tile {
    FrameTile rows;
    size_t npix = 0;
    Buffer accum, aov, vis, adapt;
    VkDescriptorSet set = VK_NULL_HANDLE;
  };
  std::vector<Tile> tiles(ntiles);
  for (size_t t = 0; t < ntiles; ++t) {
    Tile& tl = tiles[t];
    tl.rows = plan.tiles[t];
    tl.npix = size_t(scene.width) * tl.rows.rows;
    tl.accum = dq.own(ctx.create_buffer(tl.npix * sizeof(vec4), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly, "accum"));
    tl.aov = dq.own(ctx.create_buffer(want_aov_accum ? tl.npix * sizeof(AovAccum) : 16, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                               MemUse::GpuOnly, "aov accum"));
    tl.adapt = dq.own(ctx.create_buffer(adaptive ? tl.npix * sizeof(AdaptivePixel) : sizeof(AdaptivePixel),
                                        VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly, "adaptive"));
    tl.vis = dq.own(ctx.create_buffer(want_vis ? tl.npix * sizeof(Visibility) : 16, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                               MemUse::GpuOnly, "visibility"));
  }
  Buffer counters = dq.own(ctx.create_buffer(sizeof(RenderCounters), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly,
                                      "counters"));
  if (!want_aov_accum) {
    res.skipped.push_back("first-hit AOV accumulation (no albedo/specular_albedo/roughness asked)");
    res.savings.push_back({"first-hit AOV accumulation buffer", double(npix * sizeof(AovAccum)), -1});
  }
  if (!want_vis) {
    res.skipped.push_back("visibility passes opaque_primary/hair_primary (no N/Z/hair id AOVs asked)");
    res.savings.push_back({"visibility buffer", double(npix * sizeof(Visibility)), -1});
  }

  // The hair's screen rectangle (hair_rect.comp), read by hair_primary.
  const bool hair_rect = want_vis && hair_in_bvh && scene.hair_primary_bounds && gpu.hair_verts.size >= sizeof(vec4);
  Buffer rect = dq.own(ctx.create_buffer(sizeof(uvec4), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_TRANSFER_DST_BIT |
                                  VK_BUFFER_USAGE_TRANSFER_SRC_BIT, MemUse::GpuOnly, "hair rect"));
  ComputeKernel* rect_kernel = nullptr;
  VkDescriptorSet rect_set = VK_NULL_HANDLE;
  // Grooms that skinning moves on the GPU get their part of the rectangle from hair_rect.comp over their vertices;
  // the others from their vertices on the CPU (groom_screen_rect, below, once the camera is known).
  std::vector<std::pair<uint32_t, uint32_t>> rect_gpu_ranges;  // first vertex, vertex count
  if (hair_rect) {
    for (uint32_t g = 0; g < scene.grooms.size(); ++g)
      if (scene.grooms[g].skin_mesh >= 0 && !scene.grooms[g].vertices.empty())
        rect_gpu_ranges.push_back({gpu.groom_table[g].offsets.x, uint32_t(scene.grooms[g].vertices.size())});
  }
  if (!rect_gpu_ranges.empty()) {
    rect_kernel = &kernel("hair_rect.comp", {B_CS_HAIR_VERTS, B_CS_RECT}, sizeof(HairRectPush), 1, created_pipelines);
    rect_set = rect_kernel->make_set({{B_CS_HAIR_VERTS, &gpu.hair_verts}, {B_CS_RECT, &rect}});
  }

  // The map and its marginal CDF on the device: a cached map's copies are uploaded once and kept with it.
  const std::vector<float> no_marginal = {0.f};
  const std::vector<float>& marginal = env_sampling ? env_dist->marginal : no_marginal;
  auto upload_env = [&](Buffer& texels_gpu, Buffer& marginal_gpu) {
    texels_gpu = ctx.create_buffer(std::max<size_t>(env_px.size(), 1) * sizeof(vec4), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                   MemUse::GpuOnly, "environment");
    ctx.upload(texels_gpu, env_px.data(), env_px.size() * sizeof(vec4));
    marginal_gpu = ctx.create_buffer(marginal.size() * sizeof(float), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                     MemUse::GpuOnly, "environment marginal");
    ctx.upload(marginal_gpu, marginal.data(), marginal.size() * sizeof(float));
  };
  Buffer envmap, env_marginal;
  const bool env_kept = env_cache && env_texels == &env_cache->texels;
  if (env_kept && env_cache->gpu_texels.buffer != VK_NULL_HANDLE) {
    envmap = env_cache->gpu_texels, env_marginal = env_cache->gpu_marginal;
    res.skipped.push_back("environment map upload (kept on the device by the warm renderer)");
  } else if (env_kept) {
    upload_env(env_cache->gpu_texels, env_cache->gpu_marginal);
    envmap = env_cache->gpu_texels, env_marginal = env_cache->gpu_marginal;
  } else {
    upload_env(envmap, env_marginal);
    envmap = dq.own(envmap), env_marginal = dq.own(env_marginal);
  }

  FrameParams fp{};
  fp.cam_pos = {scene.cam_pos[0], scene.cam_pos[1], scene.cam_pos[2], 0};
  fp.cam_right = {scene.cam_right[0], scene.cam_right[1], scene.cam_right[2], 0};
  fp.cam_up = {scene.cam_up[0], scene.cam_up[1], scene.cam_up[2], 0};
  fp.cam_forward = {scene.cam_forward[0], scene.cam_forward[1], scene.cam_forward[2], 0};
  fp.size = {scene.width, scene.height, scene.spp, 0};
  uint32_t flags = 0;
  if (scene.smooth_tangents) flags |= FLAG_SMOOTH_TANGENTS;
  if (hair_in_bvh) flags |= FLAG_HAIR_IN_BVH;
  if (has_meshes) flags |= FLAG_HAS_MESHES;
  if (want_aov_accum) flags |= FLAG_WRITE_AOVS;
  if (hair_rect) flags |= FLAG_HAIR_RECT;
  if (scene.end_caps_none()) flags |= FLAG_END_CAPS_NONE;
  if (area_lights) flags |= FLAG_AREA_LIGHTS;
  if (env_sampling) flags |= FLAG_ENV_SAMPLING;
  if (adaptive) flags |= FLAG_ADAPTIVE;
  fp.config = {scene.spp_per_batch, scene.max_bounces, scene.max_opaque_bounces, flags};
  fp.counts = {static_cast<uint32_t>(scene.lights.size()), static_cast<uint32_t>(scene.grooms.size()),
               static_cast<uint32_t>(scene.meshes.size()), scene.seed};
  fp.env_radiance = {scene.env_radiance[0], scene.env_radiance[1], scene.env_radiance[2], 0};
  uint32_t env_select_bits = 0;
  std::memcpy(&env_select_bits, &env_select, sizeof env_select_bits);
  fp.env_info = {scene.env_type == "latlong" ? ENV_LATLONG : ENV_UNIFORM, env_w, env_h, env_sampling ? env_select_bits : 0u};
  // Ray offsets follow each hit's own magnitudes (shaders/ray_offset.glsl): 2^-17 (~64 ulps) of them.
  fp.misc = {0.1f, 1.f / 131072.f, scene.clamp, scene.env_rotation};
  uint32_t threshold_bits = 0;
  std::memcpy(&threshold_bits, &scene.adaptive_threshold, sizeof threshold_bits);
  fp.path = {scene.roulette_start, scene.light_sampling, adaptive ? scene.adaptive_min_spp : 0u,
             adaptive ? threshold_bits : 0u};
  fp.bounds_min = {bounds_lo[0], bounds_lo[1], bounds_lo[2], 0};
  fp.bounds_scale = {bounds_scale[0], bounds_scale[1], bounds_scale[2], 0};
  // (the one buffer the host writes for the passes: host-visible; every other scene buffer is device-local)
  Buffer frame = dq.own(ctx.create_buffer(sizeof(FrameParams), VK_BUFFER_USAGE_UNIFORM_BUFFER_BIT, MemUse::Upload, "frame"));
  ctx.upload(frame, &fp, sizeof(fp));

  // ---- the wavefront loop's buffers and kernels (shared by the tiles, which run one after another) ------------
  size_t max_tile_pix = 0;
  for (const Tile& tl : tiles) max_tile_pix = std::max(max_tile_pix, tl.npix);
  const size_t wave_slots = wavefront ? max_tile_pix * wave_chunk : 1;
  Buffer wave_paths = dq.own(ctx.create_buffer(wave_slots * sizeof(PathState), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                        MemUse::GpuOnly, "wave paths"));
  Buffer wave_keys_buf = dq.own(ctx.create_buffer(wave_slots * sizeof(uint32_t), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                           MemUse::GpuOnly, "wave keys"));
  Buffer wave_order = dq.own(ctx.create_buffer(wave_slots * sizeof(uint32_t), VK_BUFFER_USAGE_STORAGE_BUFFER_BIT,
                                        MemUse::GpuOnly, "wave order"));
  Buffer wave_hist = dq.own(ctx.create_buffer((size_t(wavefront ? WAVE_KEYS : 0) + 1) * sizeof(uint32_t),
                                       VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly, "wave histogram"));
  Buffer wave_launch = dq.own(ctx.create_buffer(sizeof(VkTraceRaysIndirectCommandKHR),
                                         VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_INDIRECT_BUFFER_BIT,
                                         MemUse::GpuOnly, "wave launch"));
  ComputeKernel *wave_scan = nullptr, *wave_scatter = nullptr, *wave_resolve = nullptr;
  VkDescriptorSet wave_sort_set = VK_NULL_HANDLE;
  std::vector<VkDescriptorSet> wave_resolve_sets;
  if (wavefront) {
    wave_scan = &kernel("wave_scan.comp", {B_WV_HIST, B_WV_INDIRECT}, sizeof(WavePush), 1, created_pipelines);
    wave_scatter = &kernel("wave_scatter.comp", {B_WV_KEYS, B_WV_ORDER, B_WV_HIST}, sizeof(WavePush), 1,
                           created_pipelines);
    wave_resolve = &kernel("wave_resolve.comp", {B_WV_PATHS, B_WV_ACCUM, B_WV_AOV_ACCUM, B_WV_COUNTERS, B_WV_ADAPTIVE},
                           sizeof(WavePush), static_cast<uint32_t>(ntiles), created_pipelines);
    wave_sort_set = wave_scatter->make_set({{B_WV_KEYS, &wave_keys_buf}, {B_WV_ORDER, &wave_order},
                                            {B_WV_HIST, &wave_hist}});
    for (const Tile& tl : tiles)
      wave_resolve_sets.push_back(wave_resolve->make_set({{B_WV_PATHS, &wave_paths}, {B_WV_ACCUM, &tl.accum},
                                                          {B_WV_ADAPTIVE, &tl.adapt},
                                                          {B_WV_AOV_ACCUM, &tl.aov}, {B_WV_COUNTERS, &counters}}));
    res.memory_bytes["wave_buffers"] = double(wave_paths.size + wave_keys_buf.size + wave_order.size + wave_hist.size);
  }
  ComputeKernel* adaptive_kernel = nullptr;
  std::vector<VkDescriptorSet> adaptive_sets;
  if (adaptive) {
    adaptive_kernel = &kernel("adaptive_check.comp", {B_AD_ACCUM, B_AD_PIXELS, B_AD_COUNTERS}, sizeof(AdaptivePush),
                              static_cast<uint32_t>(ntiles), created_pipelines);
    for (const Tile& tl : tiles)
      adaptive_sets.push_back(adaptive_kernel->make_set({{B_AD_ACCUM, &tl.accum}, {B_AD_PIXELS, &tl.adapt},
                                                         {B_AD_COUNTERS, &counters}}));
  } else {
    res.skipped.push_back("adaptive sampling (render.adaptive off)");
  }
  VkDescriptorSet wave_scan_set =
      wavefront ? wave_scan->make_set({{B_WV_HIST, &wave_hist}, {B_WV_INDIRECT, &wave_launch}}) : VK_NULL_HANDLE;

  // ---- pipeline and descriptors ----------------------------------------------------------------------------
  t0 = Clock::now();
  if (!pipeline) {  // once per renderer: a warm renderer keeps it for every later render
    pipeline = std::make_unique<RtPipeline>(createRtPipeline(ctx, shader_dir, ctx.lss_enabled()));
    created_pipelines = true;
  } else {
    res.skipped.push_back("ray-tracing pipeline creation (kept by the warm renderer)");
  }
  RtPipeline& pl = *pipeline;
  res.timings_ms["pipeline_create"] = ms_since(t0);
  // (the compute kernels of this render, created before; 0 when every one was kept from an earlier render)
  res.timings_ms["compute_pipeline_create"] = ctx.compute_pipeline_ms - compute_ms0;
  if (created_pipelines) ctx.save_pipeline_cache();  // every pipeline of the render exists now
  const uint32_t nsets = static_cast<uint32_t>(ntiles);
  VkDescriptorPoolSize sizes[] = {{VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR, nsets},
                                  {VK_DESCRIPTOR_TYPE_UNIFORM_BUFFER, nsets},
                                  {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, B_COUNT * nsets}};
  VkDescriptorPoolCreateInfo dpi{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
  dpi.maxSets = nsets;
  dpi.poolSizeCount = 3;
  dpi.pPoolSizes = sizes;
  VkDescriptorPool desc_pool = VK_NULL_HANDLE;  // one set per frame tile
  VK_CHECK(vkCreateDescriptorPool(ctx.device, &dpi, nullptr, &desc_pool));
  dq.push([&ctx = ctx, desc_pool]() { vkDestroyDescriptorPool(ctx.device, desc_pool, nullptr); });
  for (Tile& tl : tiles) {  // one set per tile: the same scene, the tile's frame buffers
    VkDescriptorSetAllocateInfo dai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
    dai.descriptorPool = desc_pool;
    dai.descriptorSetCount = 1;
    dai.pSetLayouts = &pl.set_layout;
    VK_CHECK(vkAllocateDescriptorSets(ctx.device, &dai, &tl.set));
    const Buffer* bufs[B_COUNT] = {};
    bufs[B_FRAME] = &frame;
    bufs[B_ACCUM] = &tl.accum;
    bufs[B_AOV_ACCUM] = &tl.aov;
    bufs[B_VIS] = &tl.vis;
    bufs[B_HAIR_VERTS] = &gpu.hair_verts;
    bufs[B_HAIR_TANGENTS] = &gpu.hair_tangents;
    bufs[B_HAIR_SEGMENTS] = &gpu.hair_segments;
    bufs[B_GROOMS] = &gpu.grooms;
    bufs[B_HAIR_MATERIALS] = &gpu.materials;
    bufs[B_MESH_VERTS] = &gpu.mesh_verts;
    bufs[B_MESH_NORMALS] = &gpu.mesh_normals;
    bufs[B_MESH_INDICES] = &gpu.mesh_indices;
    bufs[B_MESHES] = &gpu.meshes;
    bufs[B_LIGHTS] = &gpu.lights;
    bufs[B_ENVMAP] = &envmap;
    bufs[B_ENV_MARGINAL] = &env_marginal;
    bufs[B_HAIR_RECT] = &rect;
    bufs[B_COUNTERS] = &counters;
    bufs[B_ADAPTIVE] = &tl.adapt;
    bufs[B_WAVE_PATHS] = &wave_paths;
    bufs[B_WAVE_KEYS] = &wave_keys_buf;
    bufs[B_WAVE_ORDER] = &wave_order;
    bufs[B_WAVE_HIST] = &wave_hist;
    std::vector<VkDescriptorBufferInfo> infos(B_COUNT);
    std::vector<VkWriteDescriptorSet> writes;
    VkWriteDescriptorSetAccelerationStructureKHR asw{VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET_ACCELERATION_STRUCTURE_KHR};
    asw.accelerationStructureCount = 1;
    asw.pAccelerationStructures = &gpu.tlas.handle;
    for (uint32_t i = 0; i < B_COUNT; ++i) {
      VkWriteDescriptorSet w{VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
      w.dstSet = tl.set;
      w.dstBinding = i;
      w.descriptorCount = 1;
      if (i == B_TLAS) {
        w.descriptorType = VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR;
        w.pNext = &asw;
      } else {
        infos[i] = {bufs[i]->buffer, 0, VK_WHOLE_SIZE};
        w.descriptorType = i == B_FRAME ? VK_DESCRIPTOR_TYPE_UNIFORM_BUFFER : VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
        w.pBufferInfo = &infos[i];
      }
      writes.push_back(w);
    }
    vkUpdateDescriptorSets(ctx.device, static_cast<uint32_t>(writes.size()), writes.data(), 0, nullptr);
  }

  auto bind = [&](VkCommandBuffer c, const Tile& tl) {
    vkCmdBindPipeline(c, VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR, pl.pipeline);
    vkCmdBindDescriptorSets(c, VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR, pl.layout, 0, 1, &tl.set, 0, nullptr);
  };
  auto push = [&](VkCommandBuffer c, const PushConstants& pc) {
    vkCmdPushConstants(c, pl.layout, VK_SHADER_STAGE_RAYGEN_BIT_KHR | VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR |
                                         VK_SHADER_STAGE_MISS_BIT_KHR | VK_SHADER_STAGE_INTERSECTION_BIT_KHR,
                       0, sizeof(pc), &pc);
  };
  auto trace = [&](VkCommandBuffer c, uint32_t raygen, const PushConstants& pc, uint32_t w, uint32_t h) {
    push(c, pc);
    ctx.vkCmdTraceRaysKHR(c, &pl.raygen[raygen], &pl.miss, &pl.hit, &pl.callable, w, h, 1);
  };

  // ---- warm-up: one ray per ray-generation shader, so that drivers which compile the pipeline at its first use
  // (lavapipe) do not charge the compile to the first timed pass. Its outputs are overwritten below.
  t0 = Clock::now();
  const std::string warm_key = res.path_loop + "|" + res.geometry_mode + (rect_kernel ? "|rect" : "");
  auto rect_push = [&](uint32_t first, uint32_t count) {
    return HairRectPush{fp.cam_pos, fp.cam_right, fp.cam_up, fp.cam_forward, {count, scene.width, scene.height, 0},
                        {first, 0, 0, 0}};
  };
  VkCommandBuffer cmd = VK_NULL_HANDLE;
  if (warmed.count(warm_key)) {
    res.skipped.push_back("pipeline warm-up (this renderer has traced " + warm_key + " before)");
  } else {
    cmd = ctx.begin_commands();
    bind(cmd, tiles[0]);
    for (uint32_t rg : {RG_OPAQUE_PRIMARY, RG_HAIR_PRIMARY, wavefront ? RG_PATHTRACE_WAVE : RG_PATHTRACE}) {
      trace(cmd, rg, PushConstants{{0, 1, 0, 0}, {0, 1, 0, 0}}, 1, 1);  // (pathtrace_wave: a wave of no slots)
      barrier_rt(cmd);
    }
    if (rect_kernel) {  // the rectangle pass too (one vertex; the real pass starts from a fresh rectangle)
      // after hair_primary's read of the rectangle above (a write after read across stages)
      VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
      mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT;
      mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT;
      vkCmdPipelineBarrier(cmd, VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT, 0,
                           1, &mb, 0, nullptr, 0, nullptr);
      const HairRectPush one = rect_push(rect_gpu_ranges[0].first, 1);
      rect_kernel->dispatch(cmd, rect_set, &one, 1, 64, 19);
    }
    ctx.submit_and_wait(cmd);
    warmed.insert(warm_key);
  }
  res.timings_ms["pipeline_warmup"] = ms_since(t0);
  check_cancel(cancel, "before the visibility passes");

  // ---- the hair's screen rectangle: static grooms here on the CPU, skinned ones on the GPU below ----------
  if (hair_rect) {
    std::array<uint32_t, 4> rc{0xffffffffu, 0xffffffffu, 0xffffffffu, 0xffffffffu};
    for (const GroomData& d : scene.grooms)
      if (d.skin_mesh < 0) groom_screen_rect(fp, d.vertices, rc);
    ctx.upload(rect, rc.data(), sizeof(rc));
  }

  // ---- visibility passes (opaque_primary, then hair_primary culled against the opaque depth) ---------
  // Poison every output first so that a pixel a pass forgot shows up as NaN in the tests. Tile by tile.
  cmd = ctx.begin_commands();
  std::vector<uint32_t> q_opaque, q_hair;
  for (size_t t = 0; t < ntiles; ++t) {
    const Tile& tl = tiles[t];
    const PushConstants pc_tile{{0, 0, 0, tl.rows.y0}};
    vkCmdFillBuffer(cmd, tl.accum.buffer, 0, VK_WHOLE_SIZE, 0x7fc00000u);
    vkCmdFillBuffer(cmd, tl.aov.buffer, 0, VK_WHOLE_SIZE, 0x7fc00000u);
    if (want_vis && (has_meshes || hair_in_bvh))
      vkCmdFillBuffer(cmd, tl.vis.buffer, 0, VK_WHOLE_SIZE, 0x7fc00000u);
    else
      vkCmdFillBuffer(cmd, tl.vis.buffer, 0, VK_WHOLE_SIZE, 0u);  // nothing to see: every pixel is a miss
    if (t == 0) vkCmdFillBuffer(cmd, counters.buffer, 0, VK_WHOLE_SIZE, 0u);  // (the warm-up may have counted)
    barrier_rt(cmd);
    bind(cmd, tl);
    if (want_vis && has_meshes) {
      q_opaque.push_back(timer.begin(cmd));
      trace(cmd, RG_OPAQUE_PRIMARY, pc_tile, scene.width, tl.rows.rows);
      timer.end(cmd, q_opaque.back());
      barrier_rt(cmd);
    }
    if (want_vis && hair_in_bvh) {
      q_hair.push_back(timer.begin(cmd));
      if (rect_kernel && t == 0) {  // skinned grooms: part of the pass's cost, so inside its timing (once)
        for (auto [first, count] : rect_gpu_ranges) {
          const HairRectPush rp = rect_push(first, count);
          rect_kernel->dispatch(cmd, rect_set, &rp, count, 64, 19);  // uint slot 19 = range.w, the chunk's first index
        }
        compute_barrier(cmd, VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR, VK_ACCESS_SHADER_READ_BIT);
        bind(cmd, tl);
      }
      trace(cmd, RG_HAIR_PRIMARY, pc_tile, scene.width, tl.rows.rows);
      timer.end(cmd, q_hair.back());
      barrier_rt(cmd);
    }
  }
  if (!hair_in_bvh) res.skipped.push_back("hair_primary (no hair in the BVH)");
  ctx.submit_and_wait(cmd);
  auto sum_ms = [&timer](const std::vector<uint32_t>& qs) {
    double ms = 0;
    for (uint32_t q : qs) ms += timer.ms(q);
    return ms;
  };
  res.timings_ms["opaque_primary"] = sum_ms(q_opaque);
  res.timings_ms["hair_primary"] = sum_ms(q_hair);
  if (hair_rect) {  // how much of the frame the hair-only pass traced
    uint32_t rc[4];
    ctx.download(rect, rc, sizeof(rc));
    const bool empty = rc[0] > ~rc[2] || rc[1] > ~rc[3];
    const double traced = empty ? 0.0 : double(~rc[2] - rc[0] + 1) * double(~rc[3] - rc[1] + 1);
    res.counts["hair_primary_rays"] = traced;
    res.hair_rect = empty ? std::vector<int64_t>{} : std::vector<int64_t>{rc[0], rc[1], ~rc[2], ~rc[3]};
    if (traced < double(npix))
      res.skipped.push_back("hair_primary rays outside the hair's screen rectangle (" +
                            std::to_string(int64_t(npix - traced)) + " of " + std::to_string(npix) + " pixels)");
  } else if (want_vis && hair_in_bvh) {
    res.counts["hair_primary_rays"] = double(npix);
  }

  // ---- path tracing, one submit per batch so progress can be reported ------------------------------------
  const auto t_pt = Clock::now();
  double pt_ms = 0;
  uint32_t samples_done = 0;
  uint32_t previews = 0;
  double preview_ms = 0;
  auto t_last_preview = t_pt;
  for (uint32_t b = 0; b < batches; ++b) {
    const auto [first, count] = batch_plan[b];
    cmd = ctx.begin_commands();
    uint32_t q = 0;
    for (size_t t = 0; t < ntiles; ++t) {  // every tile in one submit: a batch is still one progress step
      bind(cmd, tiles[t]);
      if (t == 0) q = timer.begin(cmd);
      if (!wavefront) {
        trace(cmd, RG_PATHTRACE, PushConstants{{first, count, 0, tiles[t].rows.y0}, {}}, scene.width,
              tiles[t].rows.rows);
        continue;
      }
      // Wavefront: per chunk of samples, one launch per path vertex; between two launches the live paths are
      // counted per key (by the launch), the counts turned into offsets (wave_scan) and the paths placed in key
      // order (wave_scatter); at the end the samples are summed per pixel (wave_resolve).
      const uint32_t npix_t = static_cast<uint32_t>(tiles[t].npix);
      for (uint32_t c0 = 0; c0 < count; c0 += wave_chunk) {
        const uint32_t cn = std::min(wave_chunk, count - c0);
        const uint32_t slots = npix_t * cn;
        const WavePush wp{{slots, npix_t, cn, 0}, {0, 0, 0, 0}};
        for (uint32_t d = 0; d < wave_depths; ++d) {
          vkCmdFillBuffer(cmd, wave_hist.buffer, 0, VkDeviceSize(WAVE_KEYS) * sizeof(uint32_t), 0u);
          wave_barrier(cmd);
          bind(cmd, tiles[t]);
          const PushConstants pc{{first + c0, cn, 0, tiles[t].rows.y0}, {slots, npix_t, d, 0}};
          if (d == 0) {
            const uint32_t lw = std::min(slots, WAVE_LAUNCH_WIDTH);
            trace(cmd, RG_PATHTRACE_WAVE, pc, lw, (slots + lw - 1) / lw);
          } else {  // exactly the live paths (wave_scan wrote the size)
            push(cmd, pc);
            ctx.vkCmdTraceRaysIndirectKHR(cmd, &pl.raygen[RG_PATHTRACE_WAVE], &pl.miss, &pl.hit, &pl.callable,
                                          wave_launch.address);
          }
          wave_barrier(cmd);
          if (d + 1 == wave_depths) break;
          wave_scan->dispatch(cmd, wave_scan_set, &wp, 256, 256);
          wave_barrier(cmd);
          wave_scatter->dispatch(cmd, wave_sort_set, &wp, slots, 64, 7);
          wave_barrier(cmd);
        }
        float clamp_v = scene.clamp > 0.f ? scene.clamp : 0.f;
        uint32_t clamp_bits;
        std::memcpy(&clamp_bits, &clamp_v, sizeof clamp_bits);
        const WavePush rp{{slots, npix_t, cn, first + c0},
                          {first + c0 == 0 ? 1u : 0u, (want_aov_accum ? 1u : 0u) | (adaptive ? 2u : 0u), clamp_bits, 0}};
        wave_resolve->dispatch(cmd, wave_resolve_sets[t], &rp, npix_t, 64, 7);
        wave_barrier(cmd);
        res.counts["wave_launches"] += wave_depths;
      }
    }
    // render.adaptive: which pixels have converged after this batch (within the batch's timing: it is its cost)
    if (adaptive && first + count >= scene.adaptive_min_spp && b + 1 < batches) {
      wave_barrier(cmd);
      uint32_t thr_bits;
      std::memcpy(&thr_bits, &scene.adaptive_threshold, sizeof thr_bits);
      for (size_t t = 0; t < ntiles; ++t) {
        const AdaptivePush ap{{scene.width, tiles[t].rows.rows, thr_bits, 0}, {scene.adaptive_min_spp, 0, 0, 0}};
        adaptive_kernel->dispatch(cmd, adaptive_sets[t], &ap, static_cast<uint32_t>(tiles[t].npix), 64, 3);
      }
      wave_barrier(cmd);
    }
    timer.end(cmd, q);
    ctx.submit_and_wait(cmd);
    const double ms = timer.ms(q);
    samples_done = first + count;
    res.batch_ms.push_back(ms);
    pt_ms += ms;
    if (progress) progress(b + 1, batches, first + count, ms_since(t_pt) * 1e-3);
    // a progressive preview of the frame so far (not after the last batch: the result follows)
    if (preview && !preview->path.empty() && b + 1 < batches && npix <= kPreviewMaxPixels &&
        (previews == 0 || ms_since(t_last_preview) >= preview->interval_ms)) {
      const auto tp = Clock::now();
      std::vector<vec4> px(npix);
      std::vector<AdaptivePixel> ap(adaptive ? npix : 0);
      for (const Tile& tl : tiles) {
        const size_t at = size_t(tl.rows.y0) * scene.width;
        ctx.download(tl.accum, px.data() + at, tl.npix * sizeof(vec4));
        if (adaptive) ctx.download(tl.adapt, ap.data() + at, tl.npix * sizeof(AdaptivePixel));
      }
      const float inv_done = 1.f / float(first + count);
      for (size_t i = 0; i < npix; ++i) {
        const float inv = adaptive ? 1.f / float(std::max(1u, ap[i].state.x)) : inv_done;
        vec4& v = px[i];
        v = {v.x * inv, v.y * inv, v.z * inv, v.w * inv};
        for (float* c : {&v.x, &v.y, &v.z, &v.w})
          if (!std::isfinite(*c)) *c = 0.f;
      }
      const std::string tmp = preview->path + ".tmp";
      {
        std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
        f.write(reinterpret_cast<const char*>(px.data()), static_cast<std::streamsize>(npix * sizeof(vec4)));
        if (!f) throw Error("cannot write the preview " + tmp);
      }
      std::error_code ec;
      fs::rename(tmp, preview->path, ec);
      if (ec) throw Error("cannot rename the preview into " + preview->path + ": " + ec.message());
      ++previews;
      preview_ms += ms_since(tp);
      t_last_preview = Clock::now();
      if (preview->written) preview->written(preview->path, first + count, b + 1);
    }
    // render.target_error: the frame's rel-MSE estimated from the two-buffer sums, mean over pixels of
    // (I - A)^2 / (I^2 + 0.01) per channel (I the mean of a pixel's samples, A that of its even-indexed ones:
    // E[(I - A)^2] is I's variance, so this estimates rel-MSE against the converged image, with I for it)
    if (scene.target_error > 0.f && samples_done >= scene.adaptive_min_spp) {
      std::vector<vec4> acc(npix);
      std::vector<AdaptivePixel> ap(npix);
      for (const Tile& tl : tiles) {
        const size_t at = size_t(tl.rows.y0) * scene.width;
        ctx.download(tl.accum, acc.data() + at, tl.npix * sizeof(vec4));
        ctx.download(tl.adapt, ap.data() + at, tl.npix * sizeof(AdaptivePixel));
      }
      double est = 0;
      for (size_t i = 0; i < npix; ++i) {
        const uint32_t n = ap[i].state.x;
        if (n < 2) continue;
        const double in = 1.0 / n, ia = 1.0 / ((n + 1) / 2);
        const double I[3] = {acc[i].x * in, acc[i].y * in, acc[i].z * in};
        const double A[3] = {ap[i].half_sum.x * ia, ap[i].half_sum.y * ia, ap[i].half_sum.z * ia};
        for (int c = 0; c < 3; ++c)
          if (std::isfinite(I[c]) && std::isfinite(A[c])) est += (I[c] - A[c]) * (I[c] - A[c]) / (I[c] * I[c] + 1e-2);
      }
      est /= 3.0 * double(npix);
      res.counts["error_estimate"] = est;
      res.counts["error_estimate_spp"] = samples_done;
      if (est <= scene.target_error && b + 1 < batches) {
        res.counts["target_error_reached"] = 1;
        res.skipped.push_back("path-tracing batches after the estimated rel-MSE reached render.target_error (" +
                              std::to_string(batches - b - 1) + " of " + std::to_string(batches) + ")");
        break;
      }
      res.counts["target_error_reached"] = est <= scene.target_error ? 1 : 0;
    }
    if (adaptive && b + 1 < batches) {  // every pixel converged: the frame is done
      RenderCounters rc{};
      ctx.download(counters, &rc, sizeof(rc));
      if (rc.counts.y >= npix) {
        res.skipped.push_back("path-tracing batches after every pixel converged (render.adaptive; " +
                              std::to_string(batches - b - 1) + " of " + std::to_string(batches) + ")");
        break;
      }
    }
    if (b + 1 < batches) check_cancel(cancel, "between path-tracing batches");
  }
  res.timings_ms["path_tracing"] = pt_ms;
  res.timings_ms["path_tracing_per_spp"] = pt_ms / scene.spp;
  res.timings_ms["path_tracing_wall"] = ms_since(t_pt);
  if (preview && !preview->path.empty()) {
    res.counts["previews"] = previews;
    res.timings_ms["previews"] = preview_ms;  // read-back and writes, inside path_tracing_wall
    if (npix > kPreviewMaxPixels) res.skipped.push_back("previews (the frame is over 4 M pixels)");
  }

  // ---- read back, tile by tile, into the whole frame -------------------------------------------------
  // Nothing non-finite leaves hairpt. NaN or infinite path samples were already dropped by pathtrace.rgen
  // (counts.nonfinite_samples); a value that is still not finite here (a sum of finite samples that overflowed
  // float32, an AOV) becomes the largest float of its sign (overflow) or 0 (NaN), counted in counts.nonfinite_values.
  res.beauty.resize(npix);
  if (want_vis) res.vis.resize(npix);
  if (want_aov_accum) res.aov.resize(npix);
  double frame_bytes = 0;
  for (const Tile& tl : tiles) {
    const size_t at = size_t(tl.rows.y0) * scene.width;
    ctx.download(tl.accum, res.beauty.data() + at, tl.npix * sizeof(vec4));
    if (want_vis) ctx.download(tl.vis, res.vis.data() + at, tl.npix * sizeof(Visibility));
    if (want_aov_accum) ctx.download(tl.aov, res.aov.data() + at, tl.npix * sizeof(AovAccum));
    frame_bytes += double(tl.accum.size + tl.aov.size + tl.vis.size);
  }
  // pixels whose centre sees hair first: the hair's screen coverage, what the hair-only pass's cost scales with
  if (want_vis && hair_in_bvh)
    res.counts["hair_primary_hits"] = double(std::count_if(res.vis.begin(), res.vis.end(),
                                                           [](const Visibility& v) { return v.ids.x == HIT_HAIR; }));
  {
    RenderCounters rc{};
    ctx.download(counters, &rc, sizeof(rc));
    res.counts["nonfinite_samples"] = double(rc.counts.x);
  }
  uint64_t nonfinite = 0;
  auto finite = [&nonfinite](float& v) {
    if (std::isfinite(v)) return;
    v = std::isnan(v) ? 0.f : std::copysign(std::numeric_limits<float>::max(), v);
    ++nonfinite;
  };
  auto finite4 = [&finite](vec4& v) { finite(v.x), finite(v.y), finite(v.z), finite(v.w); };
  // Each pixel's mean over the samples it took: spp for all of them, or under render.adaptive its own count (a
  // pixel that converged stopped; every pixel stops at the samples the frame reached).
  std::vector<uint32_t> taken;
  if (adaptive) {
    std::vector<AdaptivePixel> ap(npix);
    for (const Tile& tl : tiles)
      ctx.download(tl.adapt, ap.data() + size_t(tl.rows.y0) * scene.width, tl.npix * sizeof(AdaptivePixel));
    taken.resize(npix);
    double traced = 0, converged = 0;
    for (size_t i = 0; i < npix; ++i) {
      taken[i] = std::max(1u, ap[i].state.x);
      traced += ap[i].state.x;
      converged += ap[i].state.y != 0 ? 1 : 0;
    }
    res.counts["samples_traced"] = traced;
    res.counts["adaptive_converged_pixels"] = converged;
    res.counts["adaptive_mean_spp"] = traced / double(npix);
  } else {
    res.counts["samples_traced"] = double(npix) * samples_done;
  }
  const float inv_spp = 1.f / float(scene.spp);
  auto inv_of = [&](size_t i) { return adaptive && taken[i] != scene.spp ? 1.f / float(taken[i]) : inv_spp; };
  float rgb_max = 0.f;
  for (size_t i = 0; i < res.beauty.size(); ++i) {
    vec4& a = res.beauty[i];
    const float inv = inv_of(i);
    a = {a.x * inv, a.y * inv, a.z * inv, a.w * inv};
    finite4(a);
    rgb_max = std::max({rgb_max, std::fabs(a.x), std::fabs(a.y), std::fabs(a.z)});
  }
  res.rgb_max = rgb_max;
  for (size_t i = 0; i < res.aov.size(); ++i) {
    AovAccum& v = res.aov[i];
    const float inv = inv_of(i);
    v.albedo_rough = {v.albedo_rough.x * inv, v.albedo_rough.y * inv, v.albedo_rough.z * inv, v.albedo_rough.w * inv};
    v.spec_count = {v.spec_count.x * inv, v.spec_count.y * inv, v.spec_count.z * inv, v.spec_count.w * inv};
    v.normal = {v.normal.x * inv, v.normal.y * inv, v.normal.z * inv, 0.f};
    finite4(v.albedo_rough), finite4(v.spec_count), finite4(v.normal);
  }
  for (Visibility& v : res.vis) finite4(v.normal_depth);
  if (scene.wants_aov("sample_count")) {
    res.sample_count.assign(npix, samples_done);
    if (adaptive) res.sample_count = taken;
  }
  res.counts["nonfinite_values"] = double(nonfinite);
  res.memory_bytes["frame_buffers"] = frame_bytes;
  res.memory_bytes["device_peak"] = double(ctx.device_bytes_peak());         // device-local buffers only
  res.memory_bytes["host_visible_peak"] = double(ctx.host_visible_bytes_peak());  // staging, readback, uniforms
  dq.flush();  // the frame's buffers and pools; the geometry stays when it is cached
  res.timings_ms["total"] = ms_since(t_total);
  return res;
}

}  // namespace hl
