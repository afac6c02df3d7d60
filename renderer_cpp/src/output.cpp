#include "output.h"

#ifdef HAIRLOOK_WITH_OIIO
#include <OpenImageIO/imageio.h>
#endif

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

namespace hl {
namespace fs = std::filesystem;

const char* rgb_format(const RenderResult& r) { return r.rgb_max > kHalfMax ? "float" : "half"; }

// Depth written where a pixel sees nothing (finite, as compositors expect; documented in the README).
static constexpr float kBackgroundDepth = 1e10f;

void write_exr(const std::string& path, const Scene& scene, const RenderResult& r, const DeviceInfo& dev) {
#ifdef HAIRLOOK_WITH_OIIO
  using Type = OIIO::TypeDesc;
#else
  struct Type { enum { HALF, FLOAT }; };
#endif
  struct Channel {
    std::string name;
    int type;
  };
  const int rgb_type = r.rgb_max > kHalfMax ? Type::FLOAT : Type::HALF;
  std::vector<Channel> ch = {{"R", rgb_type}, {"G", rgb_type}, {"B", rgb_type}, {"A", Type::HALF}};
  const bool albedo = scene.wants_aov("albedo"), spec = scene.wants_aov("specular_albedo"),
             normal = scene.wants_aov("N"), rough = scene.wants_aov("roughness"), depth = scene.wants_aov("Z"),
             prim = scene.wants_aov("hair.primitive_id"), model = scene.wants_aov("hair.model_id"),
             count = scene.wants_aov("sample_count") && !r.sample_count.empty(),
             nmean = scene.wants_aov("normal_mean");
  if (albedo) for (const char* c : {"albedo.R", "albedo.G", "albedo.B"}) ch.push_back({c, Type::HALF});
  if (spec) for (const char* c : {"specular_albedo.R", "specular_albedo.G", "specular_albedo.B"}) ch.push_back({c, Type::HALF});
  if (normal) for (const char* c : {"N.X", "N.Y", "N.Z"}) ch.push_back({c, Type::FLOAT});
  if (rough) ch.push_back({"roughness.Y", Type::HALF});
  // the first-hit shading normal averaged over the pixel's samples (the denoiser's normal guide; N is the normal
  // at the pixel's centre)
  if (nmean) for (const char* c : {"normal_mean.X", "normal_mean.Y", "normal_mean.Z"}) ch.push_back({c, Type::HALF});
  if (depth) ch.push_back({"Z", Type::FLOAT});
  // Ids are float-exact below 2^24; -1 where the pixel's first hit is not hair.
  if (prim) ch.push_back({"hair.primitive_id", Type::FLOAT});
  if (model) ch.push_back({"hair.model_id", Type::FLOAT});
  if (count) ch.push_back({"sample_count", Type::FLOAT});  // samples the pixel took (render.adaptive: its own)

  // Converted and written in bands of rows: the frame is never copied whole a second time (16384 x 16384 is
  // 4 GiB per 4 channels).
  const size_t nc = ch.size();
  const uint32_t band = std::max<uint32_t>(1, std::min<uint32_t>(r.height, 64));
  std::vector<float> px(size_t(band) * r.width * nc);
  const Visibility miss{};
  auto fill_band = [&](uint32_t y0, uint32_t y1) {
    for (size_t i = size_t(y0) * r.width, j = 0; i < size_t(y1) * r.width; ++i, ++j) {
      float* p = &px[j * nc];
      size_t k = 0;
      const vec4& b = r.beauty[i];
      p[k++] = b.x, p[k++] = b.y, p[k++] = b.z, p[k++] = b.w;
      const Visibility& v = r.vis.empty() ? miss : r.vis[i];
      const bool is_hair = v.ids.x == HIT_HAIR, any = v.ids.x != HIT_NONE;
      if (albedo) {
        const vec4& a = r.aov[i].albedo_rough;
        p[k++] = a.x, p[k++] = a.y, p[k++] = a.z;
      }
      if (spec) {
        const vec4& s = r.aov[i].spec_count;
        p[k++] = s.x, p[k++] = s.y, p[k++] = s.z;
      }
      if (normal) p[k++] = v.normal_depth.x, p[k++] = v.normal_depth.y, p[k++] = v.normal_depth.z;
      if (rough) p[k++] = r.aov[i].albedo_rough.w;
      if (nmean) {
        const vec4& n = r.aov[i].normal;
        p[k++] = n.x, p[k++] = n.y, p[k++] = n.z;
      }
      if (depth) p[k++] = any ? v.normal_depth.w : kBackgroundDepth;
      if (prim) p[k++] = is_hair ? float(v.ids.y) : -1.f;
      if (model) p[k++] = is_hair ? float(v.ids.z) : -1.f;
      if (count) p[k++] = float(r.sample_count[i]);
    }
  };
#ifndef HAIRLOOK_WITH_OIIO
  // Built without OpenImageIO (the portable build carried to machines that lack it): raw interleaved float32
  // channels plus a JSON sidecar naming them; `hairlook exr-from-raw` turns them into the EXR.
  (void)dev;
  {
    std::ofstream raw(path + ".f32", std::ios::binary);
    for (uint32_t y = 0; y < r.height && raw; y += band) {
      const uint32_t y1 = std::min(r.height, y + band);
      fill_band(y, y1);
      raw.write(reinterpret_cast<const char*>(px.data()),
                static_cast<std::streamsize>(size_t(y1 - y) * r.width * nc * sizeof(float)));
    }
    raw.close();
    if (!raw) throw Error("cannot write " + path + ".f32: " + std::strerror(errno));
    nlohmann::json side = {{"width", r.width}, {"height", r.height}, {"channels", nlohmann::json::array()},
                           {"rgb_format", rgb_format(r)}};
    for (auto& c : ch) side["channels"].push_back(c.name);
    std::ofstream js(path + ".json");
    js << side.dump(2) << "\n";
    js.close();
    if (!js) throw Error("cannot write " + path + ".json: " + std::strerror(errno));
  }
#else
  OIIO::ImageSpec spec_out(static_cast<int>(r.width), static_cast<int>(r.height), static_cast<int>(nc), OIIO::TypeDesc::FLOAT);
  spec_out.channelnames.clear();
  for (auto& c : ch) {
    spec_out.channelnames.push_back(c.name);
    spec_out.channelformats.push_back(OIIO::TypeDesc(OIIO::TypeDesc::BASETYPE(c.type)));
  }
  spec_out.alpha_channel = 3;
  spec_out.z_channel = depth ? static_cast<int>(std::find_if(ch.begin(), ch.end(), [](const Channel& c) { return c.name == "Z"; }) - ch.begin()) : -1;
  spec_out.attribute("compression", "zip");
  spec_out.attribute("hairlook:geometry_mode", r.geometry_mode);
  spec_out.attribute("hairlook:requested_geometry_mode", scene.geometry_mode);
  spec_out.attribute("hairlook:spp", static_cast<int>(r.spp));
  spec_out.attribute("hairlook:max_bounces", static_cast<int>(scene.max_bounces));
  spec_out.attribute("hairlook:max_opaque_bounces", static_cast<int>(scene.max_opaque_bounces));
  spec_out.attribute("hairlook:seed", static_cast<int>(scene.seed));
  spec_out.attribute("hairlook:rgb_format", rgb_format(r));
  spec_out.attribute("hairlook:device", dev.name);
  spec_out.attribute("hairlook:device_uuid", dev.uuid);
  spec_out.attribute("hairlook:driver", dev.driver_name + " " + dev.driver_info);
  spec_out.attribute("hairlook:backend", dev.backend);
  spec_out.attribute("hairlook:native_lss", static_cast<int>(dev.native_lss));
  spec_out.attribute("hairlook:job", scene.job.dump());
  for (auto& [k, v] : r.timings_ms) spec_out.attribute("hairlook:timings_ms:" + k, static_cast<float>(v));
  for (auto& [k, v] : r.memory_bytes) spec_out.attribute("hairlook:memory_bytes:" + k, static_cast<float>(v));
  spec_out.attribute("renderTimeSeconds", static_cast<float>(r.timings_ms.at("total") * 1e-3));
  spec_out.attribute("samplesPerPixel", static_cast<int>(r.spp));
  spec_out.attribute("Software", "hairlook hairpt");

  auto out = OIIO::ImageOutput::create("openexr");  // by format: `path` may be a temporary name
  if (!out) throw Error("cannot create EXR writer for " + path + ": " + OIIO::geterror());
  if (!out->open(path, spec_out)) throw Error("cannot open " + path + " for writing: " + out->geterror());
  for (uint32_t y = 0; y < r.height; y += band) {
    const uint32_t y1 = std::min(r.height, y + band);
    fill_band(y, y1);
    if (!out->write_scanlines(static_cast<int>(y), static_cast<int>(y1), 0, OIIO::TypeDesc::FLOAT, px.data()))
      throw Error("writing " + path + " failed: " + out->geterror());
  }
  if (!out->close()) throw Error("writing " + path + " failed: " + out->geterror());
#endif
}

void write_metrics(const std::string& path, const Scene& scene, const RenderResult& r, const Context& ctx) {
  const DeviceInfo& d = ctx.info();
  nlohmann::json j;
  j["device"] = {{"name", d.name}, {"driver", d.driver_name + " " + d.driver_info}, {"backend", d.backend},
                 {"native_lss", d.native_lss}, {"index", d.index}, {"uuid", d.uuid}, {"type", d.type}};
  j["geometry_mode"] = r.geometry_mode;
  j["requested_geometry_mode"] = scene.geometry_mode;
  j["end_caps"] = scene.end_caps;
  j["path_loop"] = r.path_loop;
  j["requested_path_loop"] = scene.path_loop;
  j["counts"] = r.counts;
  j["timings_ms"] = r.timings_ms;
  j["timings_ms"]["path_tracing_batches"] = r.batch_ms;
  j["memory_bytes"] = r.memory_bytes;
  j["render"] = {{"width", r.width}, {"height", r.height}, {"spp", r.spp}, {"max_bounces", scene.max_bounces},
                 {"max_opaque_bounces", scene.max_opaque_bounces}, {"seed", scene.seed},
                 {"spp_per_batch", scene.spp_per_batch}, {"aovs", scene.aovs}};
  j["rgb_format"] = rgb_format(r);
  j["frame"] = {{"tiles", r.counts.count("frame_tiles") ? r.counts.at("frame_tiles") : 1.0},
                {"rows_per_tile", r.frame_rows_per_tile},
                {"limited_by", r.frame_tiles_limited_by.empty() ? nlohmann::json() : nlohmann::json(r.frame_tiles_limited_by)}};
  // status: off (no --pipeline-cache / HAIRPT_PIPELINE_CACHE), miss (no usable file: the cache started empty and
  // was written), hit (a file of this device loaded); driver_hit: the ray-tracing pipeline's creation feedback
  // (null without one). Pipeline creation time: timings_ms.pipeline_create (ray tracing), compute_pipeline_create.
  j["pipeline_cache"] = {{"status", ctx.pipeline_cache_status},
                         {"path", ctx.pipeline_cache_path.empty() ? nlohmann::json() : nlohmann::json(ctx.pipeline_cache_path)},
                         {"loaded_bytes", ctx.pipeline_cache_loaded_bytes},
                         {"saved_bytes", ctx.pipeline_cache_saved_bytes},
                         {"written", ctx.pipeline_cache_written},
                         {"driver_hit", ctx.pipeline_cache_driver_hit < 0 ? nlohmann::json() : nlohmann::json(ctx.pipeline_cache_driver_hit == 1)},
                         {"warning", ctx.pipeline_cache_warning.empty() ? nlohmann::json() : nlohmann::json(ctx.pipeline_cache_warning)}};
  j["skipped"] = r.skipped;
  j["cache"] = r.cache;
  if (!r.hair_rect.empty()) j["hair_primary_rect"] = r.hair_rect;
  j["savings"] = nlohmann::json::array();
  for (auto& sv : r.savings)
    j["savings"].push_back({{"what", sv.what}, {"bytes", sv.bytes}, {"ms", sv.ms < 0 ? nlohmann::json() : nlohmann::json(sv.ms)}});
  std::vector<std::string> models;
  nlohmann::json grooms = nlohmann::json::array();
  for (auto& g : scene.grooms) {
    models.push_back(g.model);
    grooms.push_back({{"name", g.name}, {"source", g.source}, {"strands_in", g.strands_in}, {"segments_in", g.segments_in},
                      {"strands", g.strands}, {"segments", g.segments}, {"segments_emitted", g.segments_emitted},
                      {"skinned", g.skin_mesh >= 0},
                      {"lod", g.lod.is_null() ? nlohmann::json::object() : g.lod}});
  }
  j["materials"] = models;
  j["grooms"] = grooms;
  std::ofstream f(path);
  if (!f) throw Error("cannot write " + path + ": " + std::strerror(errno));
  f << j.dump(2) << "\n";
  f.close();
  if (!f) throw Error("cannot write " + path + ": " + std::strerror(errno));
}

namespace {

// DIR/.NAME.PID.tmp: in the output directory (a rename never crosses file systems), hidden, this process's own.
std::string temp_path(const std::string& dir, const std::string& name) {
  return (fs::path(dir) / ("." + name + "." + std::to_string(::getpid()) + ".tmp")).string();
}

// Flushes a written file (or a directory's entries) to the disk, so that a rename never publishes a file whose
// data is still only in the page cache.
void sync_path(const std::string& path, bool directory = false) {
  const int fd = ::open(path.c_str(), directory ? O_RDONLY | O_DIRECTORY : O_RDONLY);
  if (fd < 0) throw Error("cannot open " + path + " to flush it: " + std::strerror(errno));
  const int rc = ::fsync(fd), err = errno;
  ::close(fd);
  if (rc != 0 && !(directory && (err == EINVAL || err == EBADF)))
    throw Error("flushing " + path + " to disk failed: " + std::strerror(err));
}

// Temporary files that are removed unless committed (renamed into place).
struct Staged {
  std::vector<std::pair<std::string, std::string>> files;  // temporary, final
  bool committed = false;
  ~Staged() {
    if (committed) return;
    std::error_code ec;
    for (auto& f : files) fs::remove(f.first, ec);
  }
  void commit() {
    for (auto& f : files) sync_path(f.first);
    for (auto& f : files)
      if (std::rename(f.first.c_str(), f.second.c_str()) != 0)
        throw Error("cannot rename " + f.first + " to " + f.second + ": " + std::strerror(errno));
    committed = true;
  }
};

}  // namespace

Outputs write_outputs(const std::string& dir, const Scene& scene, const RenderResult& r, const Context& ctx) {
  Outputs o{dir + "/render.exr", dir + "/metrics.json"};
  Staged staged;
  const std::string exr_tmp = temp_path(dir, "render.exr");
#ifdef HAIRLOOK_WITH_OIIO
  staged.files.push_back({exr_tmp, o.exr});
#else
  staged.files.push_back({exr_tmp + ".f32", o.exr + ".f32"});
  staged.files.push_back({exr_tmp + ".json", o.exr + ".json"});
#endif
  const std::string metrics_tmp = temp_path(dir, "metrics.json");
  staged.files.push_back({metrics_tmp, o.metrics});  // last: renamed after the image
  write_exr(exr_tmp, scene, r, ctx.info());
  write_metrics(metrics_tmp, scene, r, ctx);
  staged.commit();
  sync_path(dir, true);
  return o;
}

}  // namespace hl
