// hairpt: headless Vulkan strand path tracer. It renders prepared scenes only (hairlook prepare writes them);
// the command-line contract (commands, stdout events, error kinds and exit codes) is docs/RENDERER.md.
//   hairpt devices [--json] [--device N|UUID]
//   hairpt render SCENE.json --out DIR [--device N|UUID] [--pipeline-cache PATH]
//   hairpt probe-lss RAYS.bin HITS.bin [--end-caps chained|none] [--device N|UUID]
//   hairpt probe-lss-geometry SCENE.json OUT.json
//   hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N|UUID]
//   hairpt probe-skin SCENE.json VERTICES.f32 [--device N|UUID]
#include <csignal>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <new>
#include <nlohmann/json.hpp>
#include <set>

#include "accel.h"
#include "layouts.h"
#include "output.h"
#include "probes.h"
#include "renderer.h"
#include "scene.h"
#include "vk_context.h"

namespace fs = std::filesystem;

namespace {

const char* const kUsage =
    "usage: hairpt devices [--json] [--device N|UUID]\n"
    "       hairpt render SCENE.json --out DIR [--device N|UUID] [--pipeline-cache PATH]\n"
    "       hairpt probe-lss RAYS.bin HITS.bin [--end-caps chained|none] [--device N|UUID]\n"
    "       hairpt probe-lss-geometry SCENE.json OUT.json\n"
    "       hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N|UUID]\n"
    "       hairpt probe-skin SCENE.json VERTICES.f32 [--device N|UUID]\n"
    "       hairpt layouts --json\n"
    "SCENE.json is a prepared scene (hairlook prepare JOB --out DIR); see docs/RENDERER.md.\n";

struct Args {
  std::string command;
  std::vector<std::string> positional;
  std::string out;
  std::string device;  // index or UUID; empty: the best device
  std::string end_caps = "chained";  // probe-lss --end-caps
  std::string pipeline_cache;        // render --pipeline-cache (a file, or a folder for one file per device)
  bool pipeline_cache_given = false;
  bool json = false;
  bool help = false;
};

Args parse_args(int argc, char** argv) {
  Args a;
  if (argc < 2)
    throw hl::UsageError("no command given (devices, render, probe-lss, probe-lss-geometry, probe-bsdf, probe-skin, "
                         "layouts); "
                         "try hairpt --help");
  a.command = argv[1];
  if (a.command == "--help" || a.command == "-h" || a.command == "help") {
    a.help = true;
    return a;
  }
  static const std::set<std::string> commands = {"devices", "render", "probe-lss", "probe-lss-geometry", "probe-bsdf",
                                                 "probe-skin", "layouts"};
  if (!commands.count(a.command))
    throw hl::UsageError("unknown command '" + a.command +
                         "' (devices, render, probe-lss, probe-lss-geometry, probe-bsdf, probe-skin, layouts)");
  const std::set<std::string> allowed = a.command == "devices"  ? std::set<std::string>{"--json", "--device"}
                                        : a.command == "render" ? std::set<std::string>{"--out", "--device", "--pipeline-cache"}
                                        : a.command == "probe-lss" ? std::set<std::string>{"--end-caps", "--device"}
                                        : a.command == "probe-lss-geometry" ? std::set<std::string>{}
                                        : a.command == "layouts" ? std::set<std::string>{"--json"}
                                                                : std::set<std::string>{"--device"};
  for (int i = 2; i < argc; ++i) {
    std::string s = argv[i];
    auto value = [&](const std::string& flag) {
      if (i + 1 >= argc) throw hl::UsageError(flag + " needs a value");
      return std::string(argv[++i]);
    };
    if (s == "--help" || s == "-h") {
      a.help = true;
    } else if (!s.empty() && s[0] == '-' && s != "-") {
      std::string flag = s, inline_value;
      const size_t eq = s.find('=');
      if (s.rfind("--", 0) == 0 && eq != std::string::npos) flag = s.substr(0, eq), inline_value = s.substr(eq + 1);
      if (!allowed.count(flag)) throw hl::UsageError("unknown option " + flag + " for hairpt " + a.command);
      const bool has_inline = eq != std::string::npos && flag.size() < s.size();
      if (flag == "--json") {
        if (has_inline) throw hl::UsageError("--json takes no value");
        a.json = true;
      } else {
        std::string v = has_inline ? inline_value : value(flag);
        if (v.empty()) throw hl::UsageError(flag + " needs a value");
        if (flag == "--device") hl::check_device_spec(v);
        if (flag == "--end-caps" && v != "chained" && v != "none")
          throw hl::UsageError("--end-caps takes chained or none (got '" + v + "')");
        if (flag == "--pipeline-cache") a.pipeline_cache_given = true;
        (flag == "--out" ? a.out : flag == "--end-caps" ? a.end_caps : flag == "--pipeline-cache" ? a.pipeline_cache : a.device) = v;
      }
    } else {
      a.positional.push_back(s);
    }
  }
  return a;
}

std::string exe_dir() {
  std::error_code ec;
  fs::path p = fs::read_symlink("/proc/self/exe", ec);
  return ec ? "." : p.parent_path().string();
}

std::string shader_dir() {
  if (const char* e = std::getenv("HAIRLOOK_SHADER_DIR")) return e;
  return exe_dir() + "/shaders";
}

int cmd_devices(const Args& a) {
  if (!a.positional.empty()) throw hl::UsageError("hairpt devices takes no arguments (got '" + a.positional[0] + "')");
  hl::Context ctx;
  const int chosen = ctx.find_device(a.device);
  if (a.json) {
    std::cout << hl::devices_json(ctx.devices(), chosen) << std::endl;
  } else {
    for (auto& d : ctx.devices())
      std::cout << (static_cast<int>(d.index) == chosen ? "* " : "  ") << d.index << ": " << d.name << " [" << d.backend
                << ", " << d.driver_name << " " << d.driver_info << "] ray tracing " << (d.can_trace() ? "yes" : "no")
                << ", native LSS " << (d.native_lss ? "yes" : "no") << ", uuid " << (d.uuid.empty() ? "-" : d.uuid)
                << (d.reason.empty() ? "" : " (" + d.reason + ")") << "\n";
  }
  return 0;
}

int cmd_render(const Args& a) {
  if (a.positional.size() != 1)
    throw hl::UsageError("hairpt render takes one prepared scene: hairpt render SCENE.json --out DIR [--device N]");
  if (a.out.empty()) throw hl::UsageError("hairpt render needs --out DIR");
  hl::Scene scene = hl::load_scene(a.positional[0]);
  std::error_code ec;
  fs::create_directories(a.out, ec);
  if (ec) throw hl::Error("cannot create the output directory " + a.out + ": " + ec.message());
  hl::Context ctx;
  const bool want_lss = scene.geometry_mode == "auto" || scene.geometry_mode == "lss";
  ctx.open_device(a.device, want_lss);
  // The pipeline cache: --pipeline-cache, else $HAIRPT_PIPELINE_CACHE (empty or unset: none).
  std::string cache = a.pipeline_cache;
  if (!a.pipeline_cache_given)
    if (const char* e = std::getenv("HAIRPT_PIPELINE_CACHE")) cache = e;
  ctx.open_pipeline_cache(cache);
  auto progress = [&scene](uint32_t batch, uint32_t batches, uint32_t samples, double elapsed) {
    nlohmann::json j = {{"event", "progress"}, {"batch", batch},     {"batches", batches},
                        {"samples", samples},  {"spp", scene.spp}, {"elapsed_s", elapsed}};
    std::cout << j.dump() << std::endl;
  };
  hl::RenderResult r = hl::render(ctx, scene, shader_dir(), progress);
  // Both files under temporary names, then renamed into place (metrics.json last); `done` only after both renames.
  const hl::Outputs out = hl::write_outputs(a.out, scene, r, ctx);
  if (r.counts.count("nonfinite_samples") && r.counts.at("nonfinite_samples") > 0)
    std::cerr << "hairpt: warning: " << int64_t(r.counts.at("nonfinite_samples"))
              << " path samples were NaN or infinite and were dropped (counts.nonfinite_samples in metrics.json)"
              << std::endl;
  std::cout << nlohmann::json({{"event", "done"}, {"exr", out.exr}, {"metrics", out.metrics}})
                   .dump(-1, ' ', false, nlohmann::json::error_handler_t::replace)
            << std::endl;
  return 0;
}

// Runs only the skinning pass of a prepared scene and writes the vertex cache (all grooms, float4 each) it made:
// tests compare it with the Python reference of the same rigid root-frame transform.
int cmd_probe_skin(const Args& a) {
  if (a.positional.size() != 2)
    throw hl::UsageError("usage: hairpt probe-skin SCENE.json VERTICES.f32 [--device N|UUID]");
  hl::Scene scene = hl::load_scene(a.positional[0]);
  hl::Context ctx;
  ctx.open_device(a.device, false);
  hl::GpuScene gpu;
  hl::upload_scene(ctx, scene, hl::GEOM_AABB, gpu);
  hl::BlasInputs keep;
  VkCommandBuffer cmd = ctx.begin_commands();
  hl::record_skinning(ctx, scene, gpu, cmd, shader_dir(), keep);
  ctx.submit_and_wait(cmd);
  std::vector<hl::vec4> verts(gpu.hair_verts.size / sizeof(hl::vec4));
  size_t n = 0;
  for (auto& g : scene.grooms) n += g.vertices.size();
  verts.resize(n);
  ctx.download(gpu.hair_verts, verts.data(), n * sizeof(hl::vec4));
  for (auto& b : keep.buffers) ctx.destroy(b);
  keep.kernels.clear();
  hl::destroy_gpu_scene(ctx, gpu);
  std::ofstream o(a.positional[1], std::ios::binary);
  o.write(reinterpret_cast<const char*>(verts.data()), static_cast<std::streamsize>(n * sizeof(hl::vec4)));
  if (!o) throw hl::Error("cannot write " + a.positional[1]);
  return 0;
}

int cmd_probe_lss(const Args& a) {
  if (a.positional.size() != 2) throw hl::UsageError("usage: hairpt probe-lss RAYS.bin HITS.bin [--device N|UUID]");
  std::ifstream f(a.positional[0], std::ios::binary | std::ios::ate);
  if (!f) throw hl::UsageError("cannot open " + a.positional[0]);
  const size_t bytes = static_cast<size_t>(f.tellg());
  if (bytes % sizeof(hl::ProbeRay)) throw hl::UsageError("probe input size is not a multiple of sizeof(ProbeRay)");
  std::vector<hl::ProbeRay> rays(bytes / sizeof(hl::ProbeRay));
  f.seekg(0);
  f.read(reinterpret_cast<char*>(rays.data()), static_cast<std::streamsize>(bytes));
  hl::Context ctx;
  ctx.open_device(a.device, false);
  std::vector<hl::ProbeHit> hits = hl::probe_lss(ctx, rays, shader_dir(), a.end_caps == "none");
  std::ofstream o(a.positional[1], std::ios::binary);
  o.write(reinterpret_cast<const char*>(hits.data()), static_cast<std::streamsize>(hits.size() * sizeof(hl::ProbeHit)));
  if (!o) throw hl::Error("cannot write " + a.positional[1]);
  return 0;
}

// The native LSS geometry hairpt would build for each groom of a prepared scene (lss_geometry: live segments only,
// the end-caps mode), as JSON, without a device: tests check it where no device has native LSS.
int cmd_probe_lss_geometry(const Args& a) {
  if (a.positional.size() != 2) throw hl::UsageError("usage: hairpt probe-lss-geometry SCENE.json OUT.json");
  const hl::Scene scene = hl::load_scene(a.positional[0]);
  nlohmann::json grooms = nlohmann::json::array();
  for (const hl::GroomData& d : scene.grooms) {
    const hl::LssGeometry l = hl::lss_geometry(d, scene.end_caps_none());
    grooms.push_back({{"segments_emitted", d.segs.size()}, {"primitives", l.index.size()}, {"dead", l.dead},
                      {"index", l.index}, {"segment", l.segment},
                      {"indexing_mode", "successive"},
                      {"end_caps_mode", l.end_caps == VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_NONE_NV ? "none" : "chained"}});
  }
  std::ofstream o(a.positional[1]);
  o << nlohmann::json({{"end_caps", scene.end_caps}, {"grooms", grooms}}).dump() << "\n";
  if (!o) throw hl::Error("cannot write " + a.positional[1]);
  return 0;
}

// Queries: BsdfProbeIn[], material: one HairMaterialGpu (or several, picked by mode.y), results: BsdfProbeOut[] (raw little-endian structs).
int cmd_probe_bsdf(const Args& a) {
  if (a.positional.size() != 3)
    throw hl::UsageError("usage: hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N|UUID]");
  // Reads a file of whole T records straight into a vector (no intermediate copy: the arrays can be large).
  auto read_records = [](const std::string& path, auto& v, const char* what) {
    using T = typename std::remove_reference_t<decltype(v)>::value_type;
    std::ifstream f(path, std::ios::binary | std::ios::ate);
    if (!f) throw hl::UsageError("cannot open " + path);
    const size_t bytes = static_cast<size_t>(f.tellg());
    if (bytes == 0 || bytes % sizeof(T))
      throw hl::UsageError(path + ": size is not a positive multiple of sizeof(" + what + ") = " + std::to_string(sizeof(T)));
    v.resize(bytes / sizeof(T));
    f.seekg(0);
    f.read(reinterpret_cast<char*>(v.data()), static_cast<std::streamsize>(bytes));
    if (!f) throw hl::Error("cannot read " + path);
  };
  std::vector<hl::BsdfProbeIn> queries;
  std::vector<hl::HairMaterialGpu> materials;
  read_records(a.positional[0], queries, "BsdfProbeIn");
  read_records(a.positional[1], materials, "HairMaterialGpu");
  hl::Context ctx;
  ctx.open_device(a.device, false);
  std::vector<hl::BsdfProbeOut> res = hl::probe_bsdf(ctx, queries, materials, shader_dir());
  std::ofstream o(a.positional[2], std::ios::binary);
  o.write(reinterpret_cast<const char*>(res.data()), static_cast<std::streamsize>(res.size() * sizeof(hl::BsdfProbeOut)));
  if (!o) throw hl::Error("cannot write " + a.positional[2]);
  return 0;
}

// The one place failures are reported: one JSON line on stdout (the stream that carries the progress events),
// one human line on stderr, and the kind's exit code.
int report_error(hl::ErrorKind kind, const std::string& message) {
  const nlohmann::json j = {{"event", "error"}, {"kind", hl::error_kind_name(kind)}, {"message", message}};
  std::cout << j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) << std::endl;
  std::cerr << "hairpt: error: " << message << std::endl;
  return hl::error_exit_code(kind);
}

}  // namespace

int main(int argc, char** argv) {
  // A file-size limit (RLIMIT_FSIZE) makes a write fail with EFBIG, reported as an error, instead of killing the
  // process half-way through an output (which would stay under its temporary name, never its final one).
  std::signal(SIGXFSZ, SIG_IGN);
  try {
    Args a = parse_args(argc, argv);
    if (a.help) {
      std::cout << kUsage;
      return 0;
    }
    if (a.command == "devices") return cmd_devices(a);
    if (a.command == "layouts") {  // no device needed: the compiler's offsets of the host_device.h records
      if (!a.positional.empty() || !a.json) throw hl::UsageError("usage: hairpt layouts --json");
      std::cout << hl::layouts_json().dump() << std::endl;
      return 0;
    }
    if (a.command == "render") return cmd_render(a);
    if (a.command == "probe-lss") return cmd_probe_lss(a);
    if (a.command == "probe-skin") return cmd_probe_skin(a);
    if (a.command == "probe-lss-geometry") return cmd_probe_lss_geometry(a);
    return cmd_probe_bsdf(a);
  } catch (const hl::Error& e) {
    return report_error(e.kind, e.what());
  } catch (const std::bad_alloc&) {
    return report_error(hl::ErrorKind::OutOfMemory, "out of host memory (std::bad_alloc)");
  } catch (const std::exception& e) {
    return report_error(hl::ErrorKind::Internal, e.what());
  } catch (...) {
    return report_error(hl::ErrorKind::Internal, "unknown exception");
  }
}
