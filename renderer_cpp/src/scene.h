// The prepared scene (scene.json + raw arrays) that `hairlook prepare` writes from a validated job.
#pragma once
#include <array>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "../../shaders/host_device.h"

namespace hl {

// scene.json's "format" and the one "version" this hairpt reads (hairlook.schema.scene SCENE_FORMAT / SCENE_VERSION;
// docs/RENDERER.md has the versioning rule).
inline constexpr const char* kSceneFormat = "hairlook-prepared";
inline constexpr int kSceneVersion = 3;

struct GroomData {
  std::string name, source;
  uint32_t strands = 0, strands_in = 0, segments = 0, segments_in = 0;  // segments: live (radius > 0)
  uint32_t segments_emitted = 0;  // rows of segs (more than `segments` when dropped segments keep radius 0)
  std::vector<vec4> vertices;     // xyz, radius
  std::vector<vec4> tangents;     // unit tangent, w = parameter along the strand
  std::vector<SegmentRef> segs;   // BVH order; first_vertex is local to this groom
  HairMaterialGpu material{};
  std::string model;
  float max_radius = 0.f;
  // lss_emulated: up to this many consecutive segments of one strand share a box (prepare.py puts them next to
  // each other in segs); 1 = one box per segment.
  uint32_t segments_per_box = 1;
  // lss_emulated: each segment's box split into this many boxes along the segment (tighter boxes, more of them);
  // 1 = one box per segment. Not combined with segments_per_box > 1.
  uint32_t boxes_per_segment = 1;
  // with boxes_per_segment > 1: the boxes in their own BVH order, one uint each (segment index << 2 | box index);
  // empty: each segment's boxes consecutive in segment order
  std::vector<uint32_t> box_table;
  // Skinning (optional): vertices/tangents above are the rest pose; the GPU moves them with mesh `skin_mesh`.
  int skin_mesh = -1;
  std::vector<HairRootSkin> skin;       // per kept strand
  std::vector<uint32_t> strand_first;   // strands + 1 entries, local vertex index of each strand's root
  nlohmann::json lod;                   // what the LOD step chose (copied into metrics)
};

struct MeshData {
  std::string name;
  std::vector<vec4> positions, normals;
  std::vector<uint32_t> indices;
  std::vector<vec4> rest_positions;     // only for animated meshes (skinning reads rest and deformed)
  vec4 albedo{};
};

struct Scene {
  nlohmann::json job;        // the validated job, every default filled
  // The content hash of everything the renderer uploads and builds as geometry (hairlook.prepare writes it):
  // a warm renderer keeps device buffers and acceleration structures under this key (plus the resolved mode).
  // Empty: not cacheable.
  std::string geometry_key;
  std::string job_path, dir;
  std::vector<GroomData> grooms;
  std::vector<MeshData> meshes;
  std::array<float, 3> cam_pos{}, cam_forward{}, cam_right{}, cam_up{};
  std::vector<LightGpu> lights;
  std::string env_type, env_file;
  std::array<float, 3> env_radiance{};
  float env_rotation = 0.f;
  uint32_t width = 0, height = 0, spp = 0, spp_per_batch = 1, max_bounces = 0, max_opaque_bounces = 0, seed = 0;
  float clamp = 0.f;
  uint32_t roulette_start = ROULETTE_OFF;  // unless the prepared scene names a start bounce
  uint32_t light_sampling = LIGHT_SAMPLING_MIS;  // render.light_sampling (LIGHT_SAMPLING_*)
  // render.adaptive (optional in scene.json: absent or null renders every pixel with spp samples): the noise
  // threshold (-1: off; 0: the machinery on, no pixel ever converges) and the samples a pixel takes at least
  float adaptive_threshold = -1.f;
  uint32_t adaptive_min_spp = 0;
  // render.target_error (optional; <= 0: none): the frame's estimated rel-MSE to stop at, checked after each batch
  // from min_spp samples on (the adaptive machinery's two-buffer sums, with threshold 0 when render.adaptive is off)
  float target_error = 0.f;
  std::vector<std::string> aovs;
  std::string geometry_mode;
  // lss / lss_emulated shape (geometry.end_caps): "chained" = every strand vertex's sphere (native
  // END_CAPS_MODE_CHAINED with SUCCESSIVE indexing; the emulation's capped round cones), "none" = open cones.
  std::string end_caps = "chained";
  bool end_caps_none() const { return end_caps == "none"; }
  bool smooth_tangents = true;
  bool hair_primary_bounds = false;  // render.hair_primary_bounds: trace hair_primary inside the hair's screen rect
  // render.path_loop: "megakernel" (pathtrace.rgen: one launch per batch, each lane runs its paths to the end),
  // "wavefront" (pathtrace_wave.rgen: one launch per path vertex, the live rays sorted between launches) or "auto"
  std::string path_loop = "auto";

  bool wants_aov(const std::string& name) const;
};

// Reads scene.json and the arrays it names. Every field prepare always writes is required; a missing or mistyped
// field, another format or version, or a bad array file throws SceneError (kind bad_scene) naming the field.
Scene load_scene(const std::string& scene_json_path);

}  // namespace hl
