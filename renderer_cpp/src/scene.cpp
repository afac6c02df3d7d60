#include "scene.h"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "vk_context.h"

namespace hl {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

// One value of scene.json and its path there ("render.spp", "grooms[0].material.eta"), so that every error names
// the field. Required fields are read with at(); the few that prepare writes conditionally are tested with has().
class Node {
 public:
  Node(const std::string& file, const json& v, std::string path) : file_(file), v_(v), path_(std::move(path)) {}

  [[noreturn]] void fail(const std::string& what) const { throw SceneError(file_ + ": " + what); }
  [[noreturn]] void type_error(const char* expected) const {
    std::string got = v_.dump();
    if (got.size() > 60) got = got.substr(0, 57) + "...";
    fail("field \"" + path_ + "\" must be " + expected + " (got " + got + ")");
  }
  const std::string& path() const { return path_; }
  const json& raw() const { return v_; }
  bool is_null() const { return v_.is_null(); }

  bool has(const char* key) const { return object().contains(key); }
  Node at(const char* key) const {
    const json& o = object();
    auto it = o.find(key);
    const std::string p = path_.empty() ? key : path_ + "." + key;
    if (it == o.end()) fail("missing field \"" + p + "\"");
    return Node(file_, *it, p);
  }
  size_t size() const { return array().size(); }
  Node operator[](size_t i) const { return Node(file_, array()[i], path_ + "[" + std::to_string(i) + "]"); }

  const json& object() const {
    if (!v_.is_object()) type_error("an object");
    return v_;
  }
  const json& array() const {
    if (!v_.is_array()) type_error("an array");
    return v_;
  }
  int64_t integer(int64_t lo, int64_t hi) const {
    if (!v_.is_number_integer()) type_error("an integer");
    if (v_.is_number_unsigned() && v_.get<uint64_t>() > uint64_t(INT64_MAX)) range_error(lo, hi);
    const int64_t x = v_.get<int64_t>();
    if (x < lo || x > hi) range_error(lo, hi);
    return x;
  }
  uint32_t u32(uint32_t lo = 0, uint32_t hi = UINT32_MAX) const { return static_cast<uint32_t>(integer(lo, hi)); }
  float number() const {
    if (!v_.is_number()) type_error("a number");
    return v_.get<float>();
  }
  float number(float lo) const {
    const float x = number();
    if (!(x >= lo)) fail("field \"" + path_ + "\" must be >= " + json(lo).dump() + " (got " + v_.dump() + ")");
    return x;
  }
  bool boolean() const {
    if (!v_.is_boolean()) type_error("a boolean");
    return v_.get<bool>();
  }
  std::string str() const {
    if (!v_.is_string()) type_error("a string");
    return v_.get<std::string>();
  }
  std::string str_or_null() const {
    if (v_.is_null()) return {};
    if (!v_.is_string()) type_error("a string or null");
    return v_.get<std::string>();
  }
  std::string one_of(std::initializer_list<const char*> allowed) const {
    const std::string s = str();
    std::string list;
    for (const char* a : allowed) {
      if (s == a) return s;
      list += std::string(list.empty() ? "" : ", ") + a;
    }
    fail("field \"" + path_ + "\" must be one of " + list + " (got " + v_.dump() + ")");
  }
  std::array<float, 3> vec3() const {
    if (!v_.is_array() || v_.size() != 3 || !v_[0].is_number() || !v_[1].is_number() || !v_[2].is_number())
      type_error("an array of 3 numbers");
    return {v_[0].get<float>(), v_[1].get<float>(), v_[2].get<float>()};
  }
  // [[x, y, z], [x, y, z]] (bounds prepare writes for tools; checked, not used)
  void bounds() const {
    if (!v_.is_array() || v_.size() != 2) type_error("[[min x, y, z], [max x, y, z]]");
    (*this)[0].vec3();
    (*this)[1].vec3();
  }

 private:
  [[noreturn]] void range_error(int64_t lo, int64_t hi) const {
    std::string range = hi == INT64_MAX || hi == UINT32_MAX
                            ? ">= " + std::to_string(lo)
                            : "in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]";
    if (hi == UINT32_MAX && lo == 0) range = "an integer in [0, 2^32)";
    fail("field \"" + path_ + "\" must be " + range + " (got " + v_.dump() + ")");
  }
  const std::string& file_;
  const json& v_;
  std::string path_;
};

// The raw little-endian array a "..._file" field names (relative to scene.json's directory): exactly `count` T.
template <class T>
std::vector<T> read_array(const std::string& dir, const Node& field, size_t count, const char* what) {
  const std::string name = field.str();
  const fs::path p = fs::path(dir) / name;
  std::ifstream f(p, std::ios::binary | std::ios::ate);
  if (!f) field.fail("field \"" + field.path() + "\": cannot open " + p.string() + " (" + std::strerror(errno) + ")");
  const auto end = f.tellg();
  if (end < 0) field.fail("field \"" + field.path() + "\": cannot read " + p.string());
  const size_t bytes = static_cast<size_t>(end);
  if (bytes != count * sizeof(T))
    field.fail("field \"" + field.path() + "\": " + p.string() + " has " + std::to_string(bytes) + " bytes, expected " +
               std::to_string(count * sizeof(T)) + " (" + std::to_string(count) + " " + what + " of " +
               std::to_string(sizeof(T)) + " bytes)");
  std::vector<T> v(count);
  f.seekg(0);
  f.read(reinterpret_cast<char*>(v.data()), static_cast<std::streamsize>(bytes));
  if (!f) field.fail("field \"" + field.path() + "\": cannot read " + p.string());
  return v;
}

const char* const kPrepareHint =
    "prepare a job with `hairlook prepare JOB --out DIR` or render it with `hairlook render`";

}  // namespace

bool Scene::wants_aov(const std::string& name) const { return std::find(aovs.begin(), aovs.end(), name) != aovs.end(); }

Scene load_scene(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw SceneError("cannot open " + path + " (" + std::strerror(errno) + ")");
  json j;
  try {
    f >> j;
  } catch (const json::exception& e) {
    throw SceneError(path + " is not a prepared scene (not valid JSON: " + e.what() + "): " + kPrepareHint);
  }
  {
    auto fmt = j.is_object() ? j.find("format") : j.end();
    if (!j.is_object() || fmt == j.end() || *fmt != kSceneFormat) {
      std::string found;
      if (j.is_object() && fmt != j.end()) found = "; its \"format\" is " + fmt->dump();
      throw SceneError(path + " is not a prepared scene (format \"" + kSceneFormat + "\"" + found + "): " +
                       kPrepareHint);
    }
    auto ver = j.find("version");
    const std::string supported = "this hairpt reads version " + std::to_string(kSceneVersion);
    if (ver == j.end())
      throw SceneError(path + ": prepared scene has no \"version\" (" + supported +
                       "): prepare the job again with the hairlook that matches this hairpt");
    if (!ver->is_number_integer() || ver->get<int64_t>() != kSceneVersion)
      throw SceneError(path + ": prepared scene version " + ver->dump() + " is not supported (" + supported +
                       "): prepare the job again with the hairlook that matches this hairpt");
  }
  const Node root(path, j, "");
  Scene s;
  s.dir = fs::path(path).parent_path().string();
  if (s.dir.empty()) s.dir = ".";
  try {
    s.job = root.at("job").object();
    s.job_path = root.at("job_path").str();
    root.at("origin").vec3();
    if (j.contains("geometry_key") && !j["geometry_key"].is_null()) s.geometry_key = root.at("geometry_key").str();

    const Node grooms = root.at("grooms");
    for (size_t gi = 0; gi < grooms.size(); ++gi) {
      const Node g = grooms[gi];
      GroomData d;
      d.name = g.at("name").str();
      d.source = g.at("source").str();
      d.strands_in = g.at("strands_in").u32();
      d.strands = g.at("strands").u32();
      const uint32_t strands_emitted = g.at("strands_emitted").u32();
      d.segments_in = g.at("segments_in").u32();
      d.segments = g.at("segments").u32();
      // degenerate_mode zero_radius emits every segment (dropped ones with radius 0): the file holds them all.
      d.segments_emitted = g.at("segments_emitted").u32();
      const uint32_t nv = g.at("vertices").u32();
      d.vertices = read_array<vec4>(s.dir, g.at("vertices_file"), nv, "vertices");
      d.tangents = read_array<vec4>(s.dir, g.at("tangents_file"), nv, "tangents");
      d.segs = read_array<SegmentRef>(s.dir, g.at("segments_file"), d.segments_emitted, "segments");
      for (auto& sr : d.segs)
        if (sr.first_vertex + 1 >= nv) g.fail("a segment of groom " + d.name + " points past its last vertex");
      g.at("bounds").bounds();
      d.max_radius = g.at("max_radius").number(0.f);
      g.at("segment_order").str();
      g.at("segment_order_impl").str_or_null();
      d.segments_per_box = g.at("segments_per_box").u32(1, 8);
      d.boxes_per_segment = g.at("boxes_per_segment").u32(1, 4);  // 2 bits of a box-table word
      const Node bt = g.at("box_table_file");  // null: each segment's boxes consecutive in segment order
      if (!bt.is_null()) {
        d.box_table =
            read_array<uint32_t>(s.dir, bt, size_t(d.segments_emitted) * d.boxes_per_segment, "box table words");
        for (uint32_t w : d.box_table)
          if ((w >> 2) >= d.segments_emitted || (w & 3u) >= d.boxes_per_segment)
            bt.fail("a split box of groom " + d.name + " points past its segments");
      }
      d.lod = g.at("lod").object();
      // Skinning: prepare writes the three fields together for a groom bound to a mesh, else none of them.
      const bool skinned = g.has("skin_mesh") || g.has("skin_file") || g.has("strand_offsets_file");
      if (skinned) {
        d.skin_mesh = static_cast<int>(g.at("skin_mesh").u32(0, INT32_MAX));
        d.skin = read_array<HairRootSkin>(s.dir, g.at("skin_file"), strands_emitted, "strand root skinning records");
        const Node so = g.at("strand_offsets_file");
        d.strand_first = read_array<uint32_t>(s.dir, so, size_t(strands_emitted) + 1, "strand offsets");
        if (d.strand_first.back() > nv) so.fail("the strand offsets of groom " + d.name + " pass its last vertex");
      }
      const Node m = g.at("material");
      d.model = m.at("model").one_of({"chiang", "far_field"});
      const auto sa = m.at("sigma_a").vec3();
      const auto lm = m.at("lobe_mult").vec3();
      d.material.sigma_a = {sa[0], sa[1], sa[2], 0.f};
      d.material.rough = {m.at("beta_m").number(), m.at("beta_n").number(), m.at("alpha_rad").number(),
                          m.at("eta").number()};
      d.material.lobe_mult = {lm[0], lm[1], lm[2], 0.f};
      const bool vary = m.at("vary_melanin").boolean();
      const auto ml = m.at("melanin").vec3();
      const auto ts = m.at("tint_sigma_a").vec3();
      d.material.model = {d.model == "chiang" ? HAIR_MODEL_CHIANG : HAIR_MODEL_FAR_FIELD, vary ? HAIR_FLAG_VARY_MELANIN : 0u,
                          0, 0};
      d.material.melanin = {ml[0], ml[1], ml[2], 0.f};
      d.material.tint_sigma_a = {ts[0], ts[1], ts[2], 0.f};
      d.material.lookdev = {m.at("coat").number(), m.at("melanin_randomize").number(),
                            m.at("roughness_randomize").number(), 0.f};
      s.grooms.push_back(std::move(d));
    }

    const Node meshes = root.at("meshes");
    for (size_t mi = 0; mi < meshes.size(); ++mi) {
      const Node m = meshes[mi];
      MeshData d;
      d.name = m.at("name").str();
      const uint32_t nv = m.at("vertices").u32(1), nt = m.at("triangles").u32();
      d.positions = read_array<vec4>(s.dir, m.at("positions_file"), nv, "mesh positions");
      d.normals = read_array<vec4>(s.dir, m.at("normals_file"), nv, "mesh normals");
      d.indices = read_array<uint32_t>(s.dir, m.at("indices_file"), size_t(nt) * 3, "mesh indices");
      d.rest_positions = read_array<vec4>(s.dir, m.at("rest_positions_file"), nv, "mesh rest positions");
      for (uint32_t i : d.indices)
        if (i >= nv) m.fail("mesh " + d.name + " index " + std::to_string(i) + " out of range");
      const auto a = m.at("albedo").vec3();
      d.albedo = {a[0], a[1], a[2], 0.f};
      m.at("bounds").bounds();
      m.at("animated").boolean();
      m.at("time").number();
      s.meshes.push_back(std::move(d));
    }
    for (size_t gi = 0; gi < s.grooms.size(); ++gi) {
      const GroomData& g = s.grooms[gi];
      if (g.skin_mesh < 0) continue;
      const Node field = grooms[gi].at("skin_mesh");
      if (g.skin_mesh >= static_cast<int>(s.meshes.size()))
        field.fail("groom " + g.name + " is skinned to mesh " + std::to_string(g.skin_mesh) + ", which does not exist");
      const MeshData& m = s.meshes[g.skin_mesh];
      for (auto& k : g.skin)
        if (size_t(k.triangle) * 3 + 2 >= m.indices.size())
          field.fail("a strand of groom " + g.name + " is bound to a missing triangle");
    }

    const Node c = root.at("camera");
    s.cam_pos = c.at("position").vec3();
    s.cam_forward = c.at("forward").vec3();
    s.cam_right = c.at("right").vec3();
    s.cam_up = c.at("up").vec3();

    const Node lights = root.at("lights");
    for (size_t li = 0; li < lights.size(); ++li) {
      const Node l = lights[li];
      const std::string type = l.at("type").one_of({"directional", "sphere", "rect"});
      const auto dir = l.at("direction").vec3();
      const auto e = l.at("irradiance").vec3();
      const auto rad = l.at("radiance").vec3();
      const auto pos = l.at("position").vec3();
      const auto au = l.at("axis_u").vec3();
      const auto av = l.at("axis_v").vec3();
      const float radius = l.at("radius").number(0.f);
      const bool two_sided = l.at("two_sided").boolean();
      LightGpu g{};
      if (type == "directional") {
        const float c = l.at("cos_angle").number();
        if (!(c > -1.f && c <= 1.f)) l.at("cos_angle").fail("cos_angle must be in (-1, 1]");
        g.direction = {dir[0], dir[1], dir[2], c};
        g.irradiance = {e[0], e[1], e[2], 0.f};
        g.info = {LIGHT_DIRECTIONAL, 0, 0, 0};
      } else if (type == "sphere") {
        const auto& v = radius > 0.f ? rad : e;  // radius 0: a point light of intensity `irradiance`
        g.direction = {0, 0, 1, 1};
        g.irradiance = {v[0], v[1], v[2], 0.f};
        g.position = {pos[0], pos[1], pos[2], radius};
        g.info = {LIGHT_SPHERE, 0, 0, 0};
      } else {
        // area from the half extents: |2u x 2v|
        const double cx = double(au[1]) * av[2] - double(au[2]) * av[1], cy = double(au[2]) * av[0] - double(au[0]) * av[2],
                     cz = double(au[0]) * av[1] - double(au[1]) * av[0];
        const float area = float(4.0 * std::sqrt(cx * cx + cy * cy + cz * cz));
        g.direction = {dir[0], dir[1], dir[2], two_sided ? 1.f : 0.f};
        g.irradiance = {rad[0], rad[1], rad[2], 0.f};
        g.position = {pos[0], pos[1], pos[2], area};
        g.axis_u = {au[0], au[1], au[2], 0};
        g.axis_v = {av[0], av[1], av[2], 0};
        g.info = {LIGHT_RECT, 0, 0, 0};
      }
      s.lights.push_back(g);
    }

    const Node env = root.at("environment");
    s.env_type = env.at("type").one_of({"uniform", "latlong"});
    s.env_radiance = env.at("radiance").vec3();
    const Node env_file = env.at("file");  // null unless a lat-long map
    s.env_file = env_file.str_or_null();
    if (s.env_type == "latlong" && s.env_file.empty()) env_file.type_error("a file name with type \"latlong\"");
    s.env_rotation = env.at("rotation_rad").number();

    const Node r = root.at("render");
    s.width = r.at("width").u32(1);
    s.height = r.at("height").u32(1);
    s.spp = r.at("spp").u32(1);
    s.spp_per_batch = r.at("spp_per_batch").u32(1);
    s.max_bounces = r.at("max_bounces").u32();
    s.max_opaque_bounces = r.at("max_opaque_bounces").u32();
    s.seed = r.at("seed").u32();
    const Node clamp = r.at("clamp");  // null or 0: no radiance clamp
    s.clamp = clamp.is_null() ? 0.f : clamp.number(0.f);
    s.hair_primary_bounds = r.at("hair_primary_bounds").boolean();
    // optional (a scene prepared before it existed renders as "auto"; the images do not depend on it)
    if (r.has("path_loop")) s.path_loop = r.at("path_loop").one_of({"auto", "megakernel", "wavefront"});
    if (r.has("adaptive") && !r.at("adaptive").is_null()) {
      const Node ad = r.at("adaptive");
      s.adaptive_threshold = ad.at("noise_threshold").number(0.f);
      s.adaptive_min_spp = ad.at("min_spp").u32(1);
    }
    if (r.has("target_error") && !r.at("target_error").is_null()) {
      s.target_error = r.at("target_error").number(0.f);
      if (s.adaptive_threshold < 0.f) s.adaptive_threshold = 0.f, s.adaptive_min_spp = std::min<uint32_t>(16, s.spp);
    }
    const std::string ls = r.at("light_sampling").one_of({"mis", "bsdf", "light"});
    s.light_sampling = ls == "mis" ? LIGHT_SAMPLING_MIS : ls == "bsdf" ? LIGHT_SAMPLING_BSDF : LIGHT_SAMPLING_LIGHT;
    const int64_t rr = r.at("roulette_start").integer(-1, INT32_MAX);  // -1: no Russian roulette
    s.roulette_start = rr < 0 ? ROULETTE_OFF : static_cast<uint32_t>(rr);
    const Node aovs = r.at("aovs");
    for (size_t i = 0; i < aovs.size(); ++i)
      s.aovs.push_back(aovs[i].one_of({"albedo", "specular_albedo", "N", "roughness", "Z", "hair.primitive_id",
                                       "hair.model_id", "sample_count", "normal_mean"}));

    const Node g = root.at("geometry");
    s.geometry_mode = g.at("mode").one_of({"auto", "dots", "lss", "lss_emulated", "off"});
    s.smooth_tangents = g.at("smooth_tangents").boolean();
    s.end_caps = g.at("end_caps").one_of({"chained", "none"});
  } catch (const json::exception& e) {  // not expected (every read above checks its type first)
    throw SceneError(path + ": malformed prepared scene: " + e.what());
  }
  return s;
}

}  // namespace hl
