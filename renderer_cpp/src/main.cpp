// hairpt: headless Vulkan strand path tracer. It renders prepared scenes only (hairlook prepare writes them);
// the command-line contract (commands, stdout events, error kinds and exit codes) is docs/RENDERER.md.
//   hairpt devices [--json] [--device N|UUID]
//   hairpt render SCENE.json --out DIR [--device N|UUID] [--pipeline-cache PATH] [--preview PATH]
//   hairpt serve [--device N|UUID] [--pipeline-cache PATH] [--scene-cache-bytes N]   (JSON lines on stdin/stdout)
//   hairpt probe-lss RAYS.bin HITS.bin [--end-caps chained|none] [--device N|UUID]
//   hairpt probe-lss-geometry SCENE.json OUT.json
//   hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N|UUID]
//   hairpt probe-env MAP QUERIES.bin RESULTS.bin [ROTATION_RAD] [--device N|UUID]
//   hairpt probe-skin SCENE.json VERTICES.f32 [--device N|UUID]
#include <unistd.h>

#include <atomic>
#include <condition_variable>
#include <csignal>
#include <deque>
#include <mutex>
#include <thread>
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
#include "lighting.h"
#include "probes.h"
#include "renderer.h"
#include "scene.h"
#include "vk_context.h"

namespace fs = std::filesystem;

namespace {

const char* const kUsage =
    "usage: hairpt devices [--json] [--device N|UUID]\n"
    "       hairpt render SCENE.json --out DIR [--device N|UUID] [--pipeline-cache PATH] [--preview PATH]\n"
    "       hairpt serve [--device N|UUID] [--pipeline-cache PATH] [--scene-cache-bytes N]\n"
    "       hairpt probe-lss RAYS.bin HITS.bin [--end-caps chained|none] [--device N|UUID]\n"
    "       hairpt probe-lss-geometry SCENE.json OUT.json\n"
    "       hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N|UUID]\n"
    "       hairpt probe-env MAP QUERIES.bin RESULTS.bin [ROTATION_RAD] [--device N|UUID]\n"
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
  std::string scene_cache_bytes;     // serve --scene-cache-bytes (empty: a quarter of the device's memory)
  std::string preview;               // render --preview PATH (progressive previews; empty: none)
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
  static const std::set<std::string> commands = {"devices", "render", "serve", "probe-lss", "probe-lss-geometry",
                                                 "probe-bsdf", "probe-env", "probe-skin", "layouts"};
  if (!commands.count(a.command))
    throw hl::UsageError("unknown command '" + a.command +
                         "' (devices, render, probe-lss, probe-lss-geometry, probe-bsdf, probe-env, probe-skin, layouts)");
  const std::set<std::string> allowed = a.command == "devices"  ? std::set<std::string>{"--json", "--device"}
                                        : a.command == "render" ? std::set<std::string>{"--out", "--device", "--pipeline-cache", "--preview"}
                                        : a.command == "serve"  ? std::set<std::string>{"--device", "--pipeline-cache",
                                                                                       "--scene-cache-bytes"}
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
        if (flag == "--scene-cache-bytes") {
          if (v.find_first_not_of("0123456789") != std::string::npos || v.size() > 19)
            throw hl::UsageError("--scene-cache-bytes takes a whole number of bytes (got '" + v + "')");
          a.scene_cache_bytes = v;
          continue;
        }
        (flag == "--out" ? a.out : flag == "--end-caps" ? a.end_caps : flag == "--pipeline-cache" ? a.pipeline_cache
         : flag == "--preview" ? a.preview : a.device) = v;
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
  hl::PreviewRequest preview;
  preview.path = a.preview;
  preview.written = [&scene](const std::string& path, uint32_t samples, uint32_t batch) {
    std::cout << nlohmann::json({{"event", "preview"}, {"path", path}, {"samples", samples}, {"batch", batch},
                                 {"width", scene.width}, {"height", scene.height}})
                     .dump(-1, ' ', false, nlohmann::json::error_handler_t::replace)
              << std::endl;
  };
  hl::RenderResult r = hl::render(ctx, scene, shader_dir(), progress, a.preview.empty() ? nullptr : &preview);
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

// ---- hairpt serve: one long-lived renderer per device (docs/RENDERER.md, "The warm renderer") ------------------
// Requests are JSON lines on stdin, answered by JSON event lines on stdout, each carrying the request's id:
//   {"op": "render", "id": ID, "scene": SCENE.json, "out": DIR}  -> progress*, then done | error
//   {"op": "cancel", "id": ID}     the render ID stops at its next stage or batch boundary: error kind canceled
//   {"op": "warm_up", "id": ID}    -> warmed_up (every pipeline created and traced once)
//   {"op": "stats", "id": ID}      -> stats (scene cache, memory, resident set)
//   {"op": "clear_cache", "id": ID} -> cleared
//   {"op": "shutdown", "id": ID}   -> bye, exit 0 (so does the end of stdin)
// Requests run one at a time in arrival order, except cancel, which acts at once. A failed render answers error
// with its kind and the process goes on; device_lost and internal errors end it (exit code of the kind) after the
// error line, since the device or the process may be unusable: the supervisor starts a new one.
class Emitter {
 public:
  void emit(const nlohmann::json& j) {
    std::lock_guard<std::mutex> lock(mu_);
    std::cout << j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) << std::endl;
  }

 private:
  std::mutex mu_;
};

struct RequestQueue {
  std::mutex mu;
  std::condition_variable cv;
  std::deque<nlohmann::json> items;
  bool closed = false;
  std::string current;             // id of the render running now
  std::atomic<bool> cancel{false};
  std::set<std::string> cancelled;  // ids cancelled before they started
};

uint64_t resident_bytes() {
  std::ifstream f("/proc/self/statm");
  uint64_t size = 0, rss = 0;
  f >> size >> rss;
  return rss * uint64_t(sysconf(_SC_PAGESIZE));
}

int cmd_serve(const Args& a) {
  if (!a.positional.empty()) throw hl::UsageError("hairpt serve takes no arguments (got '" + a.positional[0] + "')");
  hl::Context ctx;
  ctx.open_device(a.device, true);
  std::string cache = a.pipeline_cache;
  if (!a.pipeline_cache_given)
    if (const char* e = std::getenv("HAIRPT_PIPELINE_CACHE")) cache = e;
  ctx.open_pipeline_cache(cache);
  ctx.keep_host_buffers = true;
  // The scene cache's budget: given, else a quarter of the device's memory (lavapipe reports system memory).
  const uint64_t budget =
      a.scene_cache_bytes.empty() ? ctx.info().device_local_bytes / 4 : std::stoull(a.scene_cache_bytes);
  hl::Renderer renderer(ctx, shader_dir(), budget);
  Emitter out;
  RequestQueue q;
  const hl::DeviceInfo& dev = ctx.info();
  out.emit({{"event", "ready"}, {"protocol", 1}, {"pid", int64_t(getpid())},
            {"device", {{"name", dev.name}, {"uuid", dev.uuid}, {"index", dev.index}, {"backend", dev.backend},
                        {"native_lss", dev.native_lss}}},
            {"scene_cache_budget_bytes", budget}});
  // A request's id as the key of `current` / `cancelled`: a string as is, any other JSON value as its text.
  auto id_of = [](const nlohmann::json& r) {
    const nlohmann::json id = r.value("id", nlohmann::json());
    return id.is_string() ? id.get<std::string>() : id.dump();
  };
  // The reader: requests into the queue; cancel acts at once (the render in progress checks the flag).
  std::thread reader([&q, &out, &id_of]() {
    std::string line;
    while (std::getline(std::cin, line)) {
      if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
      nlohmann::json r;
      try {
        r = nlohmann::json::parse(line);
      } catch (const nlohmann::json::exception& e) {
        out.emit({{"event", "error"}, {"id", nullptr}, {"kind", "usage"},
                  {"message", std::string("a request is not JSON: ") + e.what()}});
        continue;
      }
      if (!r.is_object() || !r.contains("op") || !r["op"].is_string()) {
        out.emit({{"event", "error"}, {"id", r.is_object() && r.contains("id") ? r["id"] : nullptr}, {"kind", "usage"},
                  {"message", "a request is a JSON object with a string \"op\""}});
        continue;
      }
      std::lock_guard<std::mutex> lock(q.mu);
      if (r["op"] == "cancel") {
        const std::string id = id_of(r);
        if (id == q.current) q.cancel = true;
        else q.cancelled.insert(id);
        continue;
      }
      q.items.push_back(std::move(r));
      q.cv.notify_one();
    }
    std::lock_guard<std::mutex> lock(q.mu);
    q.closed = true;
    q.cancel = true;  // the supervisor is gone: nobody waits for the render in progress
    q.cv.notify_one();
  });
  reader.detach();
  for (;;) {
    nlohmann::json r;
    {
      std::unique_lock<std::mutex> lock(q.mu);
      q.cv.wait(lock, [&q] { return q.closed || !q.items.empty(); });
      if (q.items.empty()) return 0;  // end of stdin
      r = std::move(q.items.front());
      q.items.pop_front();
      q.current = id_of(r);
      q.cancel = q.cancelled.erase(q.current) > 0;
    }
    const nlohmann::json id = r.value("id", nlohmann::json());
    const std::string op = r["op"];
    try {
      if (op == "shutdown") {
        out.emit({{"event", "bye"}, {"id", id}});
        return 0;
      } else if (op == "warm_up") {
        const auto t0 = std::chrono::steady_clock::now();
        nlohmann::json runs = renderer.warm_up();
        ctx.save_pipeline_cache();
        out.emit({{"event", "warmed_up"}, {"id", id}, {"runs", runs},
                  {"ms", std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count()}});
      } else if (op == "stats") {
        out.emit({{"event", "stats"}, {"id", id}, {"cache", renderer.cache_json()}, {"rss_bytes", resident_bytes()},
                  {"device_bytes_now", ctx.device_bytes_now()}, {"host_visible_bytes_now", ctx.host_visible_bytes_now()}});
      } else if (op == "clear_cache") {
        renderer.clear_cache();
        out.emit({{"event", "cleared"}, {"id", id}});
      } else if (op == "render") {
        if (!r.contains("scene") || !r["scene"].is_string() || !r.contains("out") || !r["out"].is_string())
          throw hl::UsageError("a render request needs \"scene\" (a prepared scene.json) and \"out\" (a folder)");
        const auto t0 = std::chrono::steady_clock::now();
        hl::Scene scene = hl::load_scene(r["scene"].get<std::string>());
        const std::string dir = r["out"];
        std::error_code ec;
        fs::create_directories(dir, ec);
        if (ec) throw hl::Error("cannot create the output directory " + dir + ": " + ec.message());
        auto progress = [&](uint32_t batch, uint32_t batches, uint32_t samples, double elapsed) {
          out.emit({{"event", "progress"}, {"id", id}, {"batch", batch}, {"batches", batches}, {"samples", samples},
                    {"spp", scene.spp}, {"elapsed_s", elapsed}});
        };
        hl::PreviewRequest preview;
        if (r.contains("preview")) {
          if (!r["preview"].is_string() || r["preview"].get<std::string>().empty())
            throw hl::UsageError("a render request's \"preview\" is a file path (a string)");
          preview.path = r["preview"].get<std::string>();
          preview.written = [&](const std::string& path, uint32_t samples, uint32_t batch) {
            out.emit({{"event", "preview"}, {"id", id}, {"path", path}, {"samples", samples}, {"batch", batch},
                      {"width", scene.width}, {"height", scene.height}});
          };
        }
        hl::RenderResult res = renderer.render(scene, progress, &q.cancel, preview.path.empty() ? nullptr : &preview);
        const hl::Outputs o = hl::write_outputs(dir, scene, res, ctx);
        nlohmann::json done = {{"event", "done"}, {"id", id}, {"exr", o.exr}, {"metrics", o.metrics},
                               {"ms", std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count()},
                               {"cache", res.cache}};
        if (res.counts.count("nonfinite_samples") && res.counts.at("nonfinite_samples") > 0)
          done["warning"] = std::to_string(int64_t(res.counts.at("nonfinite_samples"))) +
                            " path samples were NaN or infinite and were dropped (counts.nonfinite_samples)";
        out.emit(done);
      } else {
        throw hl::UsageError("unknown op '" + op + "' (render, cancel, warm_up, stats, clear_cache, shutdown)");
      }
    } catch (const hl::Error& e) {
      out.emit({{"event", "error"}, {"id", id}, {"kind", hl::error_kind_name(e.kind)}, {"message", e.what()}});
      if (e.kind == hl::ErrorKind::DeviceLost || e.kind == hl::ErrorKind::Internal) return hl::error_exit_code(e.kind);
      if (e.kind == hl::ErrorKind::OutOfMemory) renderer.clear_cache();
    } catch (const std::bad_alloc&) {
      out.emit({{"event", "error"}, {"id", id}, {"kind", "out_of_memory"}, {"message", "out of host memory (std::bad_alloc)"}});
      renderer.clear_cache();
    }
    std::lock_guard<std::mutex> lock(q.mu);
    q.current.clear();
    q.cancel = false;
  }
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
  hl::upload_scene(ctx, scene, scene.lights, hl::GEOM_AABB, gpu);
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

// The environment's importance sampling (envmap.glsl) on the map hairpt loads as a render would: queries
// EnvProbeIn[], results EnvProbeOut[]; one JSON line on stdout with the map's size, the distribution's integral and
// its build time.
int cmd_probe_env(const Args& a) {
  if (a.positional.size() != 3 && a.positional.size() != 4)
    throw hl::UsageError("usage: hairpt probe-env MAP QUERIES.bin RESULTS.bin [ROTATION_RAD] [--device N|UUID]");
  float rot = 0.f;
  if (a.positional.size() == 4) {
    char* end = nullptr;
    rot = std::strtof(a.positional[3].c_str(), &end);
    if (!end || *end || !std::isfinite(rot)) throw hl::UsageError("ROTATION_RAD must be a finite number (got '" + a.positional[3] + "')");
  }
  std::ifstream f(a.positional[1], std::ios::binary | std::ios::ate);
  if (!f) throw hl::UsageError("cannot open " + a.positional[1]);
  const size_t bytes = static_cast<size_t>(f.tellg());
  if (bytes == 0 || bytes % sizeof(hl::EnvProbeIn))
    throw hl::UsageError(a.positional[1] + ": size is not a positive multiple of sizeof(EnvProbeIn) = " +
                         std::to_string(sizeof(hl::EnvProbeIn)));
  std::vector<hl::EnvProbeIn> queries(bytes / sizeof(hl::EnvProbeIn));
  f.seekg(0);
  f.read(reinterpret_cast<char*>(queries.data()), static_cast<std::streamsize>(bytes));
  hl::Context ctx;
  ctx.open_device(a.device, false);
  uint32_t w = 0, h = 0;
  std::vector<hl::vec4> texels = hl::load_latlong_map(a.positional[0], ctx.info(), w, h);
  const hl::EnvDistribution d = hl::build_env_distribution(texels, w, h);
  const std::vector<float> marginal = d.marginal.empty() ? std::vector<float>(h, 0.f) : d.marginal;
  std::vector<hl::EnvProbeOut> res = hl::probe_env(ctx, queries, texels, marginal, w, h, rot, shader_dir());
  std::ofstream o(a.positional[2], std::ios::binary);
  o.write(reinterpret_cast<const char*>(res.data()), static_cast<std::streamsize>(res.size() * sizeof(hl::EnvProbeOut)));
  if (!o) throw hl::Error("cannot write " + a.positional[2]);
  std::cout << nlohmann::json({{"event", "probe"}, {"width", w}, {"height", h}, {"integral", d.integral},
                               {"sampled", !d.marginal.empty()}, {"build_ms", d.build_ms}}).dump() << std::endl;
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
    if (a.command == "serve") return cmd_serve(a);
    if (a.command == "probe-lss") return cmd_probe_lss(a);
    if (a.command == "probe-skin") return cmd_probe_skin(a);
    if (a.command == "probe-lss-geometry") return cmd_probe_lss_geometry(a);
    if (a.command == "probe-env") return cmd_probe_env(a);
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
