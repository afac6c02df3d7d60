// hairpt: headless Vulkan strand path tracer.
//   hairpt devices [--json]
//   hairpt render JOB.json|scene.json --out DIR [--device N]
//   hairpt probe-lss RAYS.bin HITS.bin [--device N]
//   hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N]
//   hairpt probe-skin scene.json VERTICES.f32 [--device N]
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>

#include "accel.h"
#include "output.h"
#include "probes.h"
#include "renderer.h"
#include "scene.h"
#include "vk_context.h"

#ifndef HAIRLOOK_PYTHON
#define HAIRLOOK_PYTHON "python3"
#endif

namespace fs = std::filesystem;

namespace {

struct ExitCode {
  int code;
};

struct Args {
  std::string command;
  std::vector<std::string> positional;
  std::string out;
  int device = -1;
  bool json = false;
};

Args parse_args(int argc, char** argv) {
  Args a;
  if (argc < 2) throw hl::Error("usage: hairpt devices [--json] | render JOB.json --out DIR [--device N] | probe-lss IN OUT | probe-bsdf QUERIES MATERIAL RESULTS");
  a.command = argv[1];
  for (int i = 2; i < argc; ++i) {
    std::string s = argv[i];
    auto value = [&](const char* flag) {
      if (i + 1 >= argc) throw hl::Error(std::string(flag) + " needs a value");
      return std::string(argv[++i]);
    };
    if (s == "--out")
      a.out = value("--out");
    else if (s == "--device") {
      std::string v = value("--device");
      char* end = nullptr;
      long d = std::strtol(v.c_str(), &end, 10);
      if (*end || d < 0) throw hl::Error("--device expects a device index >= 0 (got '" + v + "'); see `hairpt devices`");
      a.device = static_cast<int>(d);
    } else if (s == "--json")
      a.json = true;
    else if (!s.empty() && s[0] == '-')
      throw hl::Error("unknown option " + s);
    else
      a.positional.push_back(s);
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

// A raw job goes through the Python job schema (the one set of models the CLI and service share) first.
std::string prepare_job(const std::string& job, const std::string& out) {
  const std::string python = std::getenv("HAIRLOOK_PYTHON") ? std::getenv("HAIRLOOK_PYTHON") : HAIRLOOK_PYTHON;
  const std::string dir = out + "/prepared";
  pid_t pid = fork();
  if (pid == 0) {
    dup2(STDERR_FILENO, STDOUT_FILENO);  // stdout carries only progress JSON
    execlp(python.c_str(), python.c_str(), "-m", "hairlook", "prepare", job.c_str(), "--out", dir.c_str(), "--quiet",
           nullptr);
    std::fprintf(stderr, "hairpt: error: cannot run %s to prepare the job: %s\n", python.c_str(), std::strerror(errno));
    _exit(127);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) throw ExitCode{WIFEXITED(status) ? WEXITSTATUS(status) : 1};
  return dir + "/scene.json";
}

bool is_prepared(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw hl::Error("cannot open " + path);
  nlohmann::json j = nlohmann::json::parse(f, nullptr, false);
  return !j.is_discarded() && j.is_object() && j.value("format", "") == "hairlook-prepared";
}

int cmd_devices(const Args& a) {
  hl::Context ctx;
  int chosen = -1;
  {
    int best = -1;
    for (auto& d : ctx.devices())
      if (d.can_trace()) {
        int rank = d.native_lss ? 3 : (d.backend != "lavapipe" && d.type != "cpu") ? 2 : 1;
        if (best < rank) best = rank, chosen = static_cast<int>(d.index);
      }
    if (a.device >= 0) chosen = a.device;
  }
  if (a.json) {
    std::cout << hl::devices_json(ctx.devices(), chosen) << std::endl;
  } else {
    for (auto& d : ctx.devices())
      std::cout << (static_cast<int>(d.index) == chosen ? "* " : "  ") << d.index << ": " << d.name << " [" << d.backend
                << ", " << d.driver_name << " " << d.driver_info << "] ray tracing " << (d.can_trace() ? "yes" : "no")
                << ", native LSS " << (d.native_lss ? "yes" : "no") << (d.reason.empty() ? "" : " (" + d.reason + ")")
                << "\n";
  }
  return 0;
}

int cmd_render(const Args& a) {
  if (a.positional.size() != 1) throw hl::Error("usage: hairpt render JOB.json --out DIR [--device N]");
  if (a.out.empty()) throw hl::Error("render needs --out DIR");
  fs::create_directories(a.out);
  std::string scene_path = a.positional[0];
  if (!is_prepared(scene_path)) scene_path = prepare_job(scene_path, a.out);
  hl::Scene scene = hl::load_scene(scene_path);
  hl::Context ctx;
  const bool want_lss = scene.geometry_mode == "auto" || scene.geometry_mode == "lss";
  ctx.open_device(a.device, want_lss);
  auto progress = [&scene](uint32_t batch, uint32_t batches, uint32_t samples, double elapsed) {
    nlohmann::json j = {{"event", "progress"}, {"batch", batch},     {"batches", batches},
                        {"samples", samples},  {"spp", scene.spp}, {"elapsed_s", elapsed}};
    std::cout << j.dump() << std::endl;
  };
  hl::RenderResult r = hl::render(ctx, scene, shader_dir(), progress);
  const std::string exr = a.out + "/render.exr", metrics = a.out + "/metrics.json";
  hl::write_exr(exr, scene, r, ctx.info());
  hl::write_metrics(metrics, scene, r, ctx);
  std::cout << nlohmann::json({{"event", "done"}, {"exr", exr}, {"metrics", metrics}}).dump() << std::endl;
  return 0;
}

// Runs only the skinning pass of a prepared scene and writes the vertex cache (all grooms, float4 each) it made:
// tests compare it with the Python reference of the same rigid root-frame transform.
int cmd_probe_skin(const Args& a) {
  if (a.positional.size() != 2) throw hl::Error("usage: hairpt probe-skin scene.json VERTICES.f32 [--device N]");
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
  if (a.positional.size() != 2) throw hl::Error("usage: hairpt probe-lss RAYS.bin HITS.bin [--device N]");
  std::ifstream f(a.positional[0], std::ios::binary | std::ios::ate);
  if (!f) throw hl::Error("cannot open " + a.positional[0]);
  const size_t bytes = static_cast<size_t>(f.tellg());
  if (bytes % sizeof(hl::ProbeRay)) throw hl::Error("probe input size is not a multiple of sizeof(ProbeRay)");
  std::vector<hl::ProbeRay> rays(bytes / sizeof(hl::ProbeRay));
  f.seekg(0);
  f.read(reinterpret_cast<char*>(rays.data()), static_cast<std::streamsize>(bytes));
  hl::Context ctx;
  ctx.open_device(a.device, false);
  std::vector<hl::ProbeHit> hits = hl::probe_lss(ctx, rays, shader_dir());
  std::ofstream o(a.positional[1], std::ios::binary);
  o.write(reinterpret_cast<const char*>(hits.data()), static_cast<std::streamsize>(hits.size() * sizeof(hl::ProbeHit)));
  if (!o) throw hl::Error("cannot write " + a.positional[1]);
  return 0;
}

// Queries: BsdfProbeIn[], material: one HairMaterialGpu (or several, picked by mode.y), results: BsdfProbeOut[] (raw little-endian structs).
int cmd_probe_bsdf(const Args& a) {
  if (a.positional.size() != 3)
    throw hl::Error("usage: hairpt probe-bsdf QUERIES.bin MATERIAL.bin RESULTS.bin [--device N]");
  // Reads a file of whole T records straight into a vector (no intermediate copy: the arrays can be large).
  auto read_records = [](const std::string& path, auto& v, const char* what) {
    using T = typename std::remove_reference_t<decltype(v)>::value_type;
    std::ifstream f(path, std::ios::binary | std::ios::ate);
    if (!f) throw hl::Error("cannot open " + path);
    const size_t bytes = static_cast<size_t>(f.tellg());
    if (bytes == 0 || bytes % sizeof(T))
      throw hl::Error(path + ": size is not a positive multiple of sizeof(" + what + ") = " + std::to_string(sizeof(T)));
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

}  // namespace

int main(int argc, char** argv) {
  try {
    Args a = parse_args(argc, argv);
    if (a.command == "devices") return cmd_devices(a);
    if (a.command == "render") return cmd_render(a);
    if (a.command == "probe-lss") return cmd_probe_lss(a);
    if (a.command == "probe-skin") return cmd_probe_skin(a);
    if (a.command == "probe-bsdf") return cmd_probe_bsdf(a);
    throw hl::Error("unknown command '" + a.command + "' (devices, render, probe-lss, probe-bsdf)");
  } catch (const ExitCode& e) {
    return e.code;  // the job preparation already printed its message
  } catch (const std::exception& e) {
    std::cerr << "hairpt: error: " << e.what() << std::endl;
    return 1;
  }
}
