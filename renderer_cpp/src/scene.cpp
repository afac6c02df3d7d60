#include "scene.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>

#include "vk_context.h"

namespace hl {
namespace fs = std::filesystem;
using nlohmann::json;

template <class T>
static std::vector<T> read_array(const std::string& dir, const json& name, size_t count, const char* what) {
  const fs::path p = fs::path(dir) / name.get<std::string>();
  std::ifstream f(p, std::ios::binary | std::ios::ate);
  if (!f) throw Error("prepared scene: cannot open " + p.string() + " (" + what + ")");
  const size_t bytes = static_cast<size_t>(f.tellg());
  if (bytes != count * sizeof(T))
    throw Error("prepared scene: " + p.string() + " has " + std::to_string(bytes) + " bytes, expected " +
                std::to_string(count * sizeof(T)) + " for " + std::to_string(count) + " " + what);
  std::vector<T> v(count);
  f.seekg(0);
  f.read(reinterpret_cast<char*>(v.data()), static_cast<std::streamsize>(bytes));
  return v;
}

static std::array<float, 3> vec3_of(const json& j) { return {j.at(0).get<float>(), j.at(1).get<float>(), j.at(2).get<float>()}; }

bool Scene::wants_aov(const std::string& name) const { return std::find(aovs.begin(), aovs.end(), name) != aovs.end(); }

float Scene::scene_extent() const {
  float e = std::max({std::fabs(cam_pos[0]), std::fabs(cam_pos[1]), std::fabs(cam_pos[2])});
  for (auto& g : grooms)
    for (auto& v : g.vertices) e = std::max({e, std::fabs(v.x), std::fabs(v.y), std::fabs(v.z)});
  for (auto& m : meshes)
    for (auto& v : m.positions) e = std::max({e, std::fabs(v.x), std::fabs(v.y), std::fabs(v.z)});
  return e;
}

Scene load_scene(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw Error("cannot open prepared scene " + path);
  json j;
  try {
    f >> j;
  } catch (const std::exception& e) {
    throw Error("prepared scene " + path + " is not valid JSON: " + e.what());
  }
  if (j.value("format", "") != "hairlook-prepared")
    throw Error(path + " is not a prepared hairlook scene (format != hairlook-prepared)");
  Scene s;
  s.dir = fs::path(path).parent_path().string();
  try {
    s.job = j.at("job");
    s.job_path = j.value("job_path", "");
    for (auto& g : j.at("grooms")) {
      GroomData d;
      d.name = g.value("name", "");
      d.source = g.value("source", "");
      d.strands = g.at("strands");
      d.strands_in = g.at("strands_in");
      d.segments = g.at("segments");
      d.segments_in = g.at("segments_in");
      const uint32_t nv = g.at("vertices");
      d.vertices = read_array<vec4>(s.dir, g.at("vertices_file"), nv, "vertices");
      d.tangents = read_array<vec4>(s.dir, g.at("tangents_file"), nv, "tangents");
      // degenerate_mode zero_radius emits every segment (dropped ones with radius 0): the file holds them all.
      d.segments_emitted = g.value("segments_emitted", d.segments);
      d.segments_per_box = std::max(1u, std::min(8u, g.value("segments_per_box", 1u)));
      d.boxes_per_segment = std::max(1u, std::min(8u, g.value("boxes_per_segment", 1u)));
      d.segs = read_array<SegmentRef>(s.dir, g.at("segments_file"), d.segments_emitted, "segments");
      for (auto& sr : d.segs)
        if (sr.first_vertex + 1 >= nv) throw Error("prepared scene: a segment points past the last vertex of " + d.name);
      if (g.contains("box_table_file") && !g.at("box_table_file").is_null()) {
        d.box_table = read_array<uint32_t>(s.dir, g.at("box_table_file"), size_t(d.segments_emitted) * d.boxes_per_segment,
                                           "box table");
        for (uint32_t w : d.box_table)
          if ((w >> 2) >= d.segments_emitted || (w & 3u) >= d.boxes_per_segment)
            throw Error("prepared scene: a split box points past the segments of " + d.name);
      }
      d.max_radius = g.at("max_radius");
      if (g.contains("lod")) d.lod = g.at("lod");
      if (g.contains("skin_file") && !g.at("skin_file").is_null()) {
        d.skin_mesh = g.at("skin_mesh");
        const uint32_t emitted = g.value("strands_emitted", d.strands);
        d.skin = read_array<HairRootSkin>(s.dir, g.at("skin_file"), emitted, "strand root skinning records");
        d.strand_first = read_array<uint32_t>(s.dir, g.at("strand_offsets_file"), size_t(emitted) + 1, "strand offsets");
        if (d.strand_first.back() > nv) throw Error("prepared scene: strand offsets of " + d.name + " pass the last vertex");
      }
      const json& m = g.at("material");
      d.model = m.at("model").get<std::string>();
      auto sa = vec3_of(m.at("sigma_a"));
      auto lm = vec3_of(m.at("lobe_mult"));
      d.material.sigma_a = {sa[0], sa[1], sa[2], 0.f};
      d.material.rough = {m.at("beta_m").get<float>(), m.at("beta_n").get<float>(), m.at("alpha_rad").get<float>(),
                          m.at("eta").get<float>()};
      d.material.lobe_mult = {lm[0], lm[1], lm[2], 0.f};
      // Lookdev fields (absent in scenes prepared before they existed: no variation, no tint, no coat).
      const bool vary = m.value("vary_melanin", false);
      const json mel = m.value("melanin", json::array({0.0, 0.0, 0.0}));
      const json tint_sa = m.value("tint_sigma_a", json::array({0.0, 0.0, 0.0}));
      auto ml = vec3_of(mel);
      auto ts = vec3_of(tint_sa);
      d.material.model = {d.model == "chiang" ? HAIR_MODEL_CHIANG : HAIR_MODEL_FAR_FIELD, vary ? HAIR_FLAG_VARY_MELANIN : 0u,
                          0, 0};
      d.material.melanin = {ml[0], ml[1], ml[2], 0.f};
      d.material.tint_sigma_a = {ts[0], ts[1], ts[2], 0.f};
      d.material.lookdev = {m.value("coat", 0.f), m.value("melanin_randomize", 0.f), m.value("roughness_randomize", 0.f),
                            0.f};
      s.grooms.push_back(std::move(d));
    }
    for (auto& m : j.at("meshes")) {
      MeshData d;
      d.name = m.value("name", "");
      const uint32_t nv = m.at("vertices"), nt = m.at("triangles");
      d.positions = read_array<vec4>(s.dir, m.at("positions_file"), nv, "mesh positions");
      d.normals = read_array<vec4>(s.dir, m.at("normals_file"), nv, "mesh normals");
      d.indices = read_array<uint32_t>(s.dir, m.at("indices_file"), size_t(nt) * 3, "mesh indices");
      if (m.contains("rest_positions_file") && !m.at("rest_positions_file").is_null())
        d.rest_positions = read_array<vec4>(s.dir, m.at("rest_positions_file"), nv, "mesh rest positions");
      for (uint32_t i : d.indices)
        if (i >= nv) throw Error("prepared scene: mesh " + d.name + " index " + std::to_string(i) + " out of range");
      auto a = vec3_of(m.at("albedo"));
      d.albedo = {a[0], a[1], a[2], 0.f};
      s.meshes.push_back(std::move(d));
    }
    for (auto& g : s.grooms)
      if (g.skin_mesh >= 0) {
        if (g.skin_mesh >= static_cast<int>(s.meshes.size()))
          throw Error("prepared scene: groom " + g.name + " is skinned to mesh " + std::to_string(g.skin_mesh) + ", which does not exist");
        const MeshData& m = s.meshes[g.skin_mesh];
        for (auto& k : g.skin)
          if (size_t(k.triangle) * 3 + 2 >= m.indices.size()) throw Error("prepared scene: a strand of " + g.name + " is bound to a missing triangle");
      }
    const json& c = j.at("camera");
    s.cam_pos = vec3_of(c.at("position"));
    s.cam_forward = vec3_of(c.at("forward"));
    s.cam_right = vec3_of(c.at("right"));
    s.cam_up = vec3_of(c.at("up"));
    for (auto& l : j.at("lights")) {
      auto d = vec3_of(l.at("direction"));
      auto e = vec3_of(l.at("irradiance"));
      s.lights.push_back({{d[0], d[1], d[2], l.at("cos_angle").get<float>()}, {e[0], e[1], e[2], 0.f}});
    }
    const json& env = j.at("environment");
    s.env_type = env.at("type");
    s.env_radiance = vec3_of(env.at("radiance"));
    if (!env.at("file").is_null()) s.env_file = env.at("file");
    s.env_rotation = env.value("rotation_rad", 0.f);
    const json& r = j.at("render");
    s.width = r.at("width");
    s.height = r.at("height");
    s.spp = r.at("spp");
    s.spp_per_batch = std::max(1u, r.at("spp_per_batch").get<uint32_t>());
    s.max_bounces = r.at("max_bounces");
    s.max_opaque_bounces = r.at("max_opaque_bounces");
    s.seed = r.at("seed");
    s.clamp = r.value("clamp", 0.f);
    s.hair_primary_bounds = r.value("hair_primary_bounds", false);
    const int rr = r.value("roulette_start", -1);
    s.roulette_start = rr < 0 ? ROULETTE_OFF : static_cast<uint32_t>(rr);
    s.aovs = r.at("aovs").get<std::vector<std::string>>();
    const json& g = j.at("geometry");
    s.geometry_mode = g.at("mode");
    s.smooth_tangents = g.at("smooth_tangents");
  } catch (const nlohmann::json::exception& e) {
    throw Error("prepared scene " + path + " is malformed: " + e.what());
  }
  return s;
}

}  // namespace hl
