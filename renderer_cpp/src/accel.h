// Acceleration structures: one BLAS per groom and geometry type, one triangle BLAS per mesh, one TLAS.
#pragma once
#include <string>
#include <vector>

#include <functional>
#include <memory>

#include "compute.h"
#include "scene.h"
#include "vk_context.h"

namespace hl {

struct AccelStruct {
  VkAccelerationStructureKHR handle = VK_NULL_HANDLE;
  Buffer storage;
  VkDeviceAddress address = 0;
  VkDeviceSize size = 0;          // accelerationStructureSize from the build-size query (after compaction: the
                                  // compacted size)
  VkDeviceSize build_size = 0;    // the build-size query's size (before compaction)
  VkDeviceSize scratch = 0;       // buildScratchSize
  std::string kind;               // "dots", "aabb", "lss", "mesh", "tlas"
  uint32_t primitives = 0;
};

// What the acceleration-structure command buffer uses (build inputs, scratch, compute kernels); kept alive until
// that command buffer has run.
struct BlasInputs {
  std::vector<Buffer> buffers;
  std::vector<std::unique_ptr<ComputeKernel>> kernels;
  // Where the build's compute kernels come from: `provide` (a warm renderer's kernels, kept between renders), else
  // created here and kept in `kernels` until the command buffer has run.
  std::function<ComputeKernel&(const std::string& name, const std::vector<uint32_t>& bindings, uint32_t push_size,
                               uint32_t sets)>
      provide;
  ComputeKernel& kernel(Context& ctx, const std::string& dir, const std::string& name,
                        const std::vector<uint32_t>& bindings, uint32_t push_size, uint32_t sets) {
    if (provide) return provide(name, bindings, push_size, sets);
    kernels.push_back(std::make_unique<ComputeKernel>(ctx, dir, name, bindings, push_size, sets));
    return *kernels.back();
  }
};

struct GpuScene {
  // Global hair buffers (all grooms concatenated) read by hair.rchit and round_cone.rint.
  Buffer hair_verts, hair_tangents, hair_segments, grooms, materials;
  Buffer mesh_verts, mesh_normals, mesh_indices, meshes, lights;
  std::vector<Buffer> hair_inputs;   // per groom: AABBs (lss_emulated) or DOTS vertices + indices (2 per groom)
  std::vector<GroomGpu> groom_table;
  std::vector<AccelStruct> hair_blas, mesh_blas;
  AccelStruct tlas;
  Buffer instances;
  uint64_t input_bytes_hair = 0;  // build-input bytes (vertices/indices/boxes) of the hair BLAS
  VkDeviceSize scratch_peak = 0;  // the largest build scratch buffer (one shared by all BLAS builds; the TLAS's)
  uint32_t scratch_buffers = 0;   // scratch buffers allocated (one for all BLAS builds, one for the TLAS)
  VkDeviceSize scratch_shared = 0;  // scratch bytes not allocated because builds shared one buffer
  uint32_t upload_submits = 0;    // staging submits of the scene uploads
};

// What one groom's native LSS geometry holds (VkAccelerationStructureGeometryLinearSweptSpheresDataNV), built on
// the host from the prepared segments alone (no device needed: `hairpt probe-lss-geometry` prints it for tests).
// SUCCESSIVE indexing: primitive k is the segment from vertex index[k] to index[k] + 1 (local to the groom);
// segments dead under LOD (radius 0 at both ends: degenerate for native LSS) are left out, and then segment[k]
// maps primitive k back to its segment (GroomGpu.info.z/w, hair.rchit). CHAINED end caps (every vertex's sphere
// once: the emulation's capped round cones) or NONE (open cones) from geometry.end_caps.
struct LssGeometry {
  std::vector<uint32_t> index;    // first vertex of each primitive's segment
  std::vector<uint32_t> segment;  // the segment (in segs order) of each primitive
  uint32_t dead = 0;              // segments left out
  VkRayTracingLssPrimitiveEndCapsModeNV end_caps = VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_CHAINED_NV;
};
LssGeometry lss_geometry(const GroomData& groom, bool end_caps_none);

// Uploads the scene's buffers; `geometry` is GEOM_* for hair, or UINT32_MAX for hair not in the BVH.
void upload_scene(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry,
                  GpuScene& gpu);

// (Re)creates the buffers a render shades with rather than builds: the hair materials, the mesh table (offsets and
// albedo) and the lights. upload_scene calls it; a warm renderer calls it alone for a scene whose geometry it holds.
// `lights`: the scene's lights with their selection probabilities (lighting.h assign_light_selection).
void upload_shading(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, bool hair, GpuScene& gpu);
void upload_shading(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, bool hair, GpuScene& gpu,
                    Uploader& up);

// Records the skinning compute pass for every skinned groom (rest pose -> vertex cache); false if none is skinned.
bool record_skinning(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd, const std::string& shader_dir,
                     BlasInputs& keep);
// Records the compute pass that writes the BLAS inputs of DOTS and emulated-LSS grooms from the vertex cache.
void record_hair_geometry(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd,
                          const std::string& shader_dir, BlasInputs& keep);
// Records BLAS builds for every groom and mesh into `cmd` (between the caller's timestamps), all with one scratch
// buffer (in `keep`) sized to the largest build. hair_blas has one slot per groom (empty: nothing built), mesh_blas
// one per mesh.
void createBottomLevelAS(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd, BlasInputs& keep);
// Records the compacted-size queries of every BLAS into `pool` (one query each, hair then mesh) after their builds.
uint32_t record_blas_size_queries(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, VkQueryPool pool);
// With the query results: replaces each BLAS whose compacted size is smaller (or every one with `force`) by a
// compacted copy recorded into `cmd`; the originals go into `keep` to be destroyed after `cmd` has run. Returns the
// number of copies.
uint32_t record_blas_compaction(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, const std::vector<uint64_t>& sizes,
                                bool force, std::vector<AccelStruct>& keep);
void createTopLevelAS(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, BlasInputs& keep);
void destroy_as(Context& ctx, AccelStruct& a);
void destroy_gpu_scene(Context& ctx, GpuScene& gpu);

}  // namespace hl
