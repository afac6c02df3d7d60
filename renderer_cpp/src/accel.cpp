#include "accel.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <numeric>

#include "limits.h"

namespace hl {

static constexpr VkBufferUsageFlags kAsInput =
    VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR | VK_BUFFER_USAGE_STORAGE_BUFFER_BIT;

// A device-local buffer holding `data`, filled by `up`'s batched staging copies (visible after up.flush()).
template <class T>
static Buffer make_buffer(Context& ctx, Uploader& up, const std::vector<T>& data, VkBufferUsageFlags usage,
                          const char* name) {
  Buffer b = ctx.create_buffer(data.size() * sizeof(T), usage, MemUse::GpuOnly, name);
  up.upload(b, data.data(), data.size() * sizeof(T));
  return b;
}

LssGeometry lss_geometry(const GroomData& d, bool end_caps_none) {
  LssGeometry l;
  l.end_caps = end_caps_none ? VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_NONE_NV
                             : VK_RAY_TRACING_LSS_PRIMITIVE_END_CAPS_MODE_CHAINED_NV;
  const size_t nv = d.vertices.size();
  l.index.reserve(d.segs.size());
  l.segment.reserve(d.segs.size());
  for (uint32_t s = 0; s < d.segs.size(); ++s) {
    const uint32_t v = d.segs[s].first_vertex;
    // (radii are never negative in a prepared scene; NaN cannot be either: both count as dead here)
    const bool live = v + 1 < nv && (d.vertices[v].w > 0.f || d.vertices[v + 1].w > 0.f);
    if (!live) {
      ++l.dead;
      continue;
    }
    l.index.push_back(v);
    l.segment.push_back(s);
  }
  return l;
}

void upload_scene(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, uint32_t geometry,
                  GpuScene& gpu) {
  std::vector<vec4> verts, tangents;
  std::vector<SegmentRef> segs;
  // With hair out of the BVH (geometry.mode off) nothing reads the hair arrays: upload none of them.
  const bool hair = geometry != UINT32_MAX;
  for (uint32_t g = 0; hair && g < scene.grooms.size(); ++g) {
    const GroomData& d = scene.grooms[g];
    GroomGpu gg{};
    gg.offsets = {static_cast<uint32_t>(verts.size()), static_cast<uint32_t>(segs.size()),
                  static_cast<uint32_t>(d.segs.size()), g};
    // lss_emulated may split each segment's box into boxes_per_segment boxes along the segment (info.y)
    const uint32_t split = geometry == GEOM_AABB && d.segments_per_box <= 1 ? std::max(1u, d.boxes_per_segment) : 1u;
    gg.info = {geometry, split, 0, 0};
    for (SegmentRef s : d.segs) {
      s.first_vertex += gg.offsets.x;
      s.groom = g;
      segs.push_back(s);
    }
    verts.insert(verts.end(), d.vertices.begin(), d.vertices.end());
    tangents.insert(tangents.end(), d.tangents.begin(), d.tangents.end());
    gpu.groom_table.push_back(gg);
  }
  // lss_emulated with segments_per_box > 1: a box table per groom, appended after every groom's segments in the
  // same buffer (a uint per box: its first segment, local to the groom, plus one end entry; packed 4 per
  // SegmentRef-sized record). A box is a run of up to segments_per_box table-consecutive segments of one strand
  // with consecutive vertices (prepare.py emits them so). GroomGpu.info.z = box count, info.w = the table's first
  // uint in the buffer; info.z = 0: one box per segment (BLAS primitive = segment). Split boxes in their own order
  // (boxes_per_segment > 1 with a prepared box table, info.y = boxes per segment) use the same two fields; their
  // table holds one uint per box: the segment << 2 | the box's index along it.
  std::vector<uint32_t> words;
  const size_t words_base = segs.size() * 4;
  for (uint32_t g = 0; geometry == GEOM_AABB && g < scene.grooms.size(); ++g) {
    const GroomData& d = scene.grooms[g];
    const uint32_t k = d.segments_per_box, n = static_cast<uint32_t>(d.segs.size());
    GroomGpu& gg = gpu.groom_table[g];
    if (gg.info.y > 1 && !d.box_table.empty()) {  // split boxes in their own order: info.y > 1 and info.z > 0
      gg.info.w = static_cast<uint32_t>(words_base + words.size());
      gg.info.z = static_cast<uint32_t>(d.box_table.size());
      words.insert(words.end(), d.box_table.begin(), d.box_table.end());
      continue;
    }
    if (k <= 1 || n == 0) continue;
    gg.info.w = static_cast<uint32_t>(words_base + words.size());
    uint32_t boxes = 0;
    for (uint32_t i = 0; i < n;) {
      words.push_back(i);
      ++boxes;
      uint32_t j = 1;
      while (j < k && i + j < n && d.segs[i + j].strand == d.segs[i].strand &&
             d.segs[i + j].first_vertex == d.segs[i].first_vertex + j)
        ++j;
      i += j;
    }
    words.push_back(n);
    gg.info.z = boxes;
  }
  // Native LSS with dead segments (left out of the BLAS, lss_geometry): the primitive -> segment table, one uint per
  // primitive, in the same appended words (GroomGpu.info.z = primitives, info.w = the table's first uint).
  for (uint32_t g = 0; geometry == GEOM_LSS && g < scene.grooms.size(); ++g) {
    const LssGeometry l = lss_geometry(scene.grooms[g], scene.end_caps_none());
    if (l.dead == 0 || l.segment.empty()) continue;
    GroomGpu& gg = gpu.groom_table[g];
    gg.info.w = static_cast<uint32_t>(words_base + words.size());
    gg.info.z = static_cast<uint32_t>(l.segment.size());
    words.insert(words.end(), l.segment.begin(), l.segment.end());
  }
  while (words.size() % 4) words.push_back(0);
  for (size_t w = 0; w < words.size(); w += 4) segs.push_back({words[w], words[w + 1], words[w + 2], words[w + 3]});
  if (words_base + words.size() >= (size_t(1) << 32))
    throw SceneError("too many hair segments for one segment buffer (segments and box tables: under 2^32 words)");
  if (verts.size() >= (1u << 31)) throw SceneError("too many hair vertices for one vertex buffer (under 2^31)");
  // Every array below is one storage-buffer binding of the ray-tracing pipeline: refused here, before anything is
  // allocated, when it is larger than the device binds (maxStorageBufferRange) or allocates.
  const DeviceInfo& dev = ctx.info();
  const std::string hair_hint = "render fewer hair vertices (lod.strand_fraction, a groom source's max_points) or on a "
                                "device with a larger limit";
  auto count_of = [](size_t n, size_t bytes) { return " (" + std::to_string(n) + " x " + std::to_string(bytes) + " B)"; };
  require_binding("hair vertices" + count_of(verts.size(), sizeof(vec4)), verts.size() * sizeof(vec4), dev, hair_hint);
  require_binding("hair tangents" + count_of(tangents.size(), sizeof(vec4)), tangents.size() * sizeof(vec4), dev, hair_hint);
  require_binding("hair segments and box tables" + count_of(segs.size(), sizeof(SegmentRef)), segs.size() * sizeof(SegmentRef),
                  dev, hair_hint);
  size_t n_mesh_verts = 0, n_mesh_indices = 0;
  for (const MeshData& m : scene.meshes) n_mesh_verts += m.positions.size(), n_mesh_indices += m.indices.size();
  const std::string mesh_hint = "decimate the meshes or render on a device with a larger limit";
  require_binding("mesh vertices" + count_of(n_mesh_verts, sizeof(vec4)), n_mesh_verts * sizeof(vec4), dev, mesh_hint);
  require_binding("mesh triangle indices" + count_of(n_mesh_indices, sizeof(uint32_t)), n_mesh_indices * sizeof(uint32_t),
                  dev, mesh_hint);
  // Every scene buffer device-local, filled by staging copies batched into as few submits as the staging budget
  // allows (one for a scene under it).
  size_t n_mesh_normals = 0;
  for (const MeshData& m : scene.meshes) n_mesh_normals += m.normals.size();
  const VkDeviceSize expected = (verts.size() + tangents.size() + n_mesh_verts + n_mesh_normals) * sizeof(vec4) +
                                segs.size() * sizeof(SegmentRef) + n_mesh_indices * sizeof(uint32_t) +
                                gpu.groom_table.size() * sizeof(GroomGpu) + (hair ? scene.grooms.size() : 0) * sizeof(HairMaterialGpu) +
                                scene.meshes.size() * sizeof(MeshGpu) + scene.lights.size() * sizeof(LightGpu) + 16 * 10;
  Uploader up(ctx, expected);
  gpu.hair_verts = make_buffer(ctx, up, verts, kAsInput, "hair vertices");
  gpu.hair_tangents = make_buffer(ctx, up, tangents, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "hair tangents");
  gpu.hair_segments = make_buffer(ctx, up, segs, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "hair segments");
  gpu.grooms = make_buffer(ctx, up, gpu.groom_table, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "grooms");

  std::vector<vec4> mv, mn;
  std::vector<uint32_t> mi;
  for (const MeshData& m : scene.meshes) {
    mi.insert(mi.end(), m.indices.begin(), m.indices.end());
    mv.insert(mv.end(), m.positions.begin(), m.positions.end());
    mn.insert(mn.end(), m.normals.begin(), m.normals.end());
  }
  gpu.mesh_verts = make_buffer(ctx, up, mv, kAsInput, "mesh vertices");
  gpu.mesh_normals = make_buffer(ctx, up, mn, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "mesh normals");
  gpu.mesh_indices = make_buffer(ctx, up, mi, kAsInput, "mesh indices");
  upload_shading(ctx, scene, lights, hair, gpu, up);
  up.flush();
  gpu.upload_submits += up.submits();
}

void upload_shading(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, bool hair, GpuScene& gpu,
                    Uploader& up) {
  for (Buffer* b : {&gpu.materials, &gpu.meshes, &gpu.lights}) ctx.destroy(*b);
  std::vector<HairMaterialGpu> mats;
  for (uint32_t g = 0; hair && g < scene.grooms.size(); ++g) mats.push_back(scene.grooms[g].material);
  gpu.materials = make_buffer(ctx, up, mats, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "hair materials");
  std::vector<MeshGpu> mt;
  uint32_t first_index = 0, first_vertex = 0;
  for (const MeshData& m : scene.meshes) {
    MeshGpu g{};
    g.offsets = {first_index, first_vertex, static_cast<uint32_t>(m.indices.size() / 3), 0};
    g.albedo = m.albedo;
    first_index += static_cast<uint32_t>(m.indices.size());
    first_vertex += static_cast<uint32_t>(m.positions.size());
    mt.push_back(g);
  }
  gpu.meshes = make_buffer(ctx, up, mt, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "meshes");
  gpu.lights = make_buffer(ctx, up, lights, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, "lights");
}

void upload_shading(Context& ctx, const Scene& scene, const std::vector<LightGpu>& lights, bool hair, GpuScene& gpu) {
  Uploader up(ctx, 4096 + scene.grooms.size() * sizeof(HairMaterialGpu) + scene.meshes.size() * sizeof(MeshGpu) +
                       lights.size() * sizeof(LightGpu));
  upload_shading(ctx, scene, lights, hair, gpu, up);
  up.flush();
  gpu.upload_submits += up.submits();
}

// Orders acceleration-structure builds and copies recorded so far before the ones (or the reads) that follow.
static void as_barrier(VkCommandBuffer cmd) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR;
  mb.dstAccessMask = VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR | VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR;
  vkCmdPipelineBarrier(cmd, VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                       VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR, 0, 1, &mb, 0, nullptr, 0, nullptr);
}

// The AS object of `as.size` bytes (its storage buffer, handle and device address) for `as.kind`.
static void create_as_object(Context& ctx, AccelStruct& as, VkAccelerationStructureTypeKHR type) {
  as.storage = ctx.create_buffer(as.size, VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_STORAGE_BIT_KHR, MemUse::GpuOnly,
                                 as.kind.c_str());
  VkAccelerationStructureCreateInfoKHR ci{VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_CREATE_INFO_KHR};
  ci.buffer = as.storage.buffer;
  ci.size = as.size;
  ci.type = type;
  VK_CHECK(ctx.vkCreateAccelerationStructureKHR(ctx.device, &ci, nullptr, &as.handle));
  ctx.name_object(reinterpret_cast<uint64_t>(as.handle), VK_OBJECT_TYPE_ACCELERATION_STRUCTURE_KHR, as.kind.c_str());
  VkAccelerationStructureDeviceAddressInfoKHR ai{VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_DEVICE_ADDRESS_INFO_KHR};
  ai.accelerationStructure = as.handle;
  as.address = ctx.vkGetAccelerationStructureDeviceAddressKHR(ctx.device, &ai);
}

// One acceleration-structure build to record: its geometry (a native LSS geometry's data kept alongside; pNext is
// pointed at it when used, so a build may be copied), primitive count, kind and where its AccelStruct goes.
struct AsBuild {
  VkAccelerationStructureGeometryKHR geom{VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR};
  VkAccelerationStructureGeometryLinearSweptSpheresDataNV lss{
      VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_LINEAR_SWEPT_SPHERES_DATA_NV};
  bool is_lss = false;
  uint32_t primitives = 0;
  const char* kind = "";
  AccelStruct* target = nullptr;
};

static VkAccelerationStructureBuildGeometryInfoKHR build_info(VkAccelerationStructureTypeKHR type,
                                                              const VkAccelerationStructureGeometryKHR& geom) {
  VkAccelerationStructureBuildGeometryInfoKHR bi{VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR};
  bi.type = type;
  bi.flags = VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR;
  if (type == VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR) bi.flags |= VK_BUILD_ACCELERATION_STRUCTURE_ALLOW_COMPACTION_BIT_KHR;
  bi.mode = VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR;
  bi.geometryCount = 1;
  bi.pGeometries = &geom;
  return bi;
}

// Sizes every build (the build-size query, checked against the allocation limit), creates their AS objects, then
// records them all with ONE scratch buffer, sized to the largest build's scratch (each build's scratch address a
// multiple of minAccelerationStructureScratchOffsetAlignment), as nvpro's BLAS builder does. Builds that share the
// scratch are ordered by an acceleration-structure barrier (build writes before the next build's reads and writes
// of the scratch); the last one is followed by one too (the size queries, compaction copies and the TLAS build
// read the results). The scratch goes into `keep` (freed once `cmd` has run).
static void record_builds(Context& ctx, VkCommandBuffer cmd, VkAccelerationStructureTypeKHR type,
                          std::vector<AsBuild>& builds, GpuScene& gpu, BlasInputs& keep) {
  if (builds.empty()) return;
  const VkDeviceSize align = std::max<VkDeviceSize>(ctx.info().min_as_scratch_alignment, 1);
  const std::string as_hint = "render fewer primitives (hair segments, mesh triangles) or on a device with a larger limit";
  VkDeviceSize scratch_max = 0;
  for (AsBuild& b : builds) {
    b.geom.pNext = b.is_lss ? &b.lss : nullptr;
    AccelStruct& as = *b.target;
    as = AccelStruct{};
    as.kind = b.kind;
    as.primitives = b.primitives;
    const VkAccelerationStructureBuildGeometryInfoKHR bi = build_info(type, b.geom);
    VkAccelerationStructureBuildSizesInfoKHR sz{VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR};
    ctx.vkGetAccelerationStructureBuildSizesKHR(ctx.device, VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, &bi,
                                                &b.primitives, &sz);
    as.size = as.build_size = sz.accelerationStructureSize;
    as.scratch = sz.buildScratchSize;
    // (a limit, not a lack of memory: refused as the scene it is, before allocating)
    require_allocation(std::string("the ") + b.kind + " acceleration structure (" + std::to_string(b.primitives) +
                       " primitives)", as.size, ctx.info(), as_hint);
    require_allocation(std::string("the build scratch of the ") + b.kind + " acceleration structure",
                       as.scratch + align, ctx.info(), as_hint);
    scratch_max = std::max(scratch_max, as.scratch);
  }
  for (AsBuild& b : builds) create_as_object(ctx, *b.target, type);
  Buffer scratch = ctx.create_buffer(scratch_max + align, VK_BUFFER_USAGE_STORAGE_BUFFER_BIT, MemUse::GpuOnly, "AS scratch");
  keep.buffers.push_back(scratch);
  gpu.scratch_peak = std::max(gpu.scratch_peak, scratch_max);
  ++gpu.scratch_buffers;
  for (const AsBuild& b : builds) gpu.scratch_shared += b.target->scratch;
  gpu.scratch_shared -= scratch_max;  // (what one scratch buffer per build would have added)
  const VkDeviceAddress scratch_address = (scratch.address + align - 1) / align * align;
  for (AsBuild& b : builds) {
    b.geom.pNext = b.is_lss ? &b.lss : nullptr;
    VkAccelerationStructureBuildGeometryInfoKHR bi = build_info(type, b.geom);
    bi.dstAccelerationStructure = b.target->handle;
    bi.scratchData.deviceAddress = scratch_address;
    VkAccelerationStructureBuildRangeInfoKHR range{b.primitives, 0, 0, 0};
    const VkAccelerationStructureBuildRangeInfoKHR* pr = &range;
    ctx.vkCmdBuildAccelerationStructuresKHR(cmd, 1, &bi, &pr);
    as_barrier(cmd);  // the next build reuses the scratch; the size queries and the TLAS read this one
  }
}

static constexpr VkDeviceSize kDotsVertexBytes = 8 * 3 * sizeof(float), kDotsIndexBytes = 12 * sizeof(uint32_t);

bool record_skinning(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd, const std::string& dir,
                     BlasInputs& keep) {
  ComputeKernel* kernel = nullptr;
  Uploader up(ctx);  // the rest pose and skinning inputs of every skinned groom, flushed before `cmd` is submitted
  for (uint32_t g = 0; g < gpu.groom_table.size(); ++g) {
    const GroomData& d = scene.grooms[g];
    if (d.skin_mesh < 0 || d.skin.empty()) continue;
    if (!kernel) {
      kernel = &keep.kernel(ctx, dir, "skin_hair.comp",
                            {B_CS_HAIR_VERTS, B_CS_HAIR_TANGENTS, B_CS_REST_VERTS, B_CS_REST_TANGENTS, B_CS_STRANDS,
                             B_CS_SKIN, B_CS_MESH_REST, B_CS_MESH_DEFORMED, B_CS_MESH_INDICES},
                            sizeof(HairComputePush), static_cast<uint32_t>(scene.grooms.size()));
    }
    const MeshData& m = scene.meshes[d.skin_mesh];
    const std::vector<vec4>& rest_pos = m.rest_positions.empty() ? m.positions : m.rest_positions;
    const VkBufferUsageFlags use = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT;
    Buffer rest = make_buffer(ctx, up, d.vertices, use, "rest hair vertices");
    Buffer rest_t = make_buffer(ctx, up, d.tangents, use, "rest hair tangents");
    Buffer strands = make_buffer(ctx, up, d.strand_first, use, "strand offsets");
    Buffer skin = make_buffer(ctx, up, d.skin, use, "root skinning");
    Buffer mrest = make_buffer(ctx, up, rest_pos, use, "skin mesh rest");
    Buffer mdef = make_buffer(ctx, up, m.positions, use, "skin mesh deformed");
    Buffer midx = make_buffer(ctx, up, m.indices, use, "skin mesh indices");
    keep.buffers.insert(keep.buffers.end(), {rest, rest_t, strands, skin, mrest, mdef, midx});
    VkDescriptorSet set = kernel->make_set({{B_CS_HAIR_VERTS, &gpu.hair_verts}, {B_CS_HAIR_TANGENTS, &gpu.hair_tangents},
                                            {B_CS_REST_VERTS, &rest}, {B_CS_REST_TANGENTS, &rest_t},
                                            {B_CS_STRANDS, &strands}, {B_CS_SKIN, &skin}, {B_CS_MESH_REST, &mrest},
                                            {B_CS_MESH_DEFORMED, &mdef}, {B_CS_MESH_INDICES, &midx}});
    HairComputePush push{{static_cast<uint32_t>(d.skin.size()), gpu.groom_table[g].offsets.x, 0, 0}, {0, 0, 0, 0}};
    kernel->dispatch(cmd, set, &push, push.range.x);
  }
  up.flush();
  gpu.upload_submits += up.submits();
  if (kernel) compute_barrier(cmd, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                              VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR);
  return kernel != nullptr;
}

// The build inputs of one groom are written in chunks whose output ranges each fit one storage-buffer binding (and
// one dispatch): a chunk binds its part of the output buffers at an offset and gets its first item in extra.y.
// A groom whose outputs fit is one chunk, bound whole (as before chunking existed).
namespace {
struct GeomChunk {
  uint32_t first = 0, count = 0;
};
std::vector<GeomChunk> geometry_chunks(const DeviceInfo& dev, uint32_t n, uint32_t geometry) {
  const uint64_t strides[2] = {geometry == GEOM_AABB ? sizeof(VkAabbPositionsKHR) : kDotsVertexBytes,
                               geometry == GEOM_AABB ? 0 : kDotsIndexBytes};
  const uint64_t range = dev.max_storage_buffer_range;
  uint64_t per = n;
  uint64_t unit = 1;  // chunks start at multiples of unit items, so every offset is aligned
  const uint64_t align = std::max<uint32_t>(dev.min_storage_buffer_offset_alignment, 1);
  for (uint64_t st : strides) {
    if (!st) continue;
    per = std::min<uint64_t>(per, range / st);
    const uint64_t u = align / std::gcd(st, align);
    unit = unit / std::gcd(unit, u) * u;
  }
  const uint64_t max_items = uint64_t(std::max<uint32_t>(dev.max_compute_wg_count[0], 65535)) * 64;  // one dispatch
  per = std::min(per, max_items);
  if (per < n) per = per / unit * unit;
  if (per == 0)
    throw SceneError("hair build inputs: one chunk of " + std::to_string(unit) + " primitives does not fit device '" +
                     dev.name + "' (maxStorageBufferRange " + std::to_string(range) + ", minStorageBufferOffsetAlignment " +
                     std::to_string(align) + ")");
  std::vector<GeomChunk> chunks;
  for (uint64_t f = 0; f < n; f += per) chunks.push_back({uint32_t(f), uint32_t(std::min<uint64_t>(per, n - f))});
  return chunks;
}
}  // namespace

void record_hair_geometry(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd, const std::string& dir,
                          BlasInputs& keep) {
  ComputeKernel* kernel = nullptr;
  const DeviceInfo& dev = ctx.info();
  gpu.hair_inputs.resize(2 * gpu.groom_table.size());
  // boxes of several segments (box table), boxes of part of a segment (split), or one primitive per segment
  auto prims_of = [](const GroomGpu& gg) {
    const uint32_t geometry = gg.info.x, nseg = gg.offsets.z;
    return geometry == GEOM_AABB && gg.info.z > 0 ? gg.info.z : geometry == GEOM_AABB ? nseg * gg.info.y : nseg;
  };
  auto has_inputs = [](const GroomGpu& gg) {
    return gg.offsets.z > 0 && (gg.info.x == GEOM_AABB || gg.info.x == GEOM_DOTS);
  };
  uint32_t sets = 0;
  for (const GroomGpu& gg : gpu.groom_table) {
    if (!has_inputs(gg)) continue;
    const uint32_t nprim = prims_of(gg);
    const std::string hint = "render fewer hair segments or on a device with a larger limit";
    if (gg.info.x == GEOM_AABB) {
      require_allocation("lss_emulated boxes (" + std::to_string(nprim) + " x 24 B)", uint64_t(nprim) * sizeof(VkAabbPositionsKHR),
                         dev, hint);
    } else {
      require_allocation("dots vertices (" + std::to_string(nprim) + " segments x 96 B)", uint64_t(nprim) * kDotsVertexBytes, dev,
                         hint + " (lss_emulated needs 24 B per segment)");
      require_allocation("dots indices (" + std::to_string(nprim) + " segments x 48 B)", uint64_t(nprim) * kDotsIndexBytes, dev, hint);
    }
    sets += static_cast<uint32_t>(geometry_chunks(dev, nprim, gg.info.x).size());
  }
  for (uint32_t g = 0; g < gpu.groom_table.size(); ++g) {
    const GroomGpu& gg = gpu.groom_table[g];
    if (!has_inputs(gg)) continue;
    const uint32_t geometry = gg.info.x, nseg = gg.offsets.z, nprim = prims_of(gg);
    if (!kernel) {
      kernel = &keep.kernel(ctx, dir, "hair_geometry.comp",
                            {B_CS_HAIR_VERTS, B_CS_SEGMENTS, B_CS_AABBS, B_CS_DOTS_VERTS, B_CS_DOTS_INDICES},
                            sizeof(HairComputePush), std::max<uint32_t>(sets, static_cast<uint32_t>(scene.grooms.size())));
    }
    Buffer& a = gpu.hair_inputs[2 * g];
    Buffer& b = gpu.hair_inputs[2 * g + 1];
    if (geometry == GEOM_AABB) {
      a = ctx.create_buffer(VkDeviceSize(nprim) * sizeof(VkAabbPositionsKHR), kAsInput, MemUse::GpuOnly, "lss_emulated boxes");
    } else {
      a = ctx.create_buffer(VkDeviceSize(nseg) * kDotsVertexBytes, kAsInput, MemUse::GpuOnly, "dots vertices");
      b = ctx.create_buffer(VkDeviceSize(nseg) * kDotsIndexBytes, kAsInput, MemUse::GpuOnly, "dots indices");
    }
    gpu.input_bytes_hair += a.size + b.size;
    const std::vector<GeomChunk> chunks = geometry_chunks(dev, nprim, geometry);
    for (const GeomChunk& c : chunks) {
      auto part = [&](const Buffer& buf, VkDeviceSize stride) {
        return chunks.size() == 1 ? ComputeKernel::Binding{0, &buf}
                                  : ComputeKernel::Binding{0, &buf, VkDeviceSize(c.first) * stride, VkDeviceSize(c.count) * stride};
      };
      ComputeKernel::Binding out_a = part(a, geometry == GEOM_AABB ? sizeof(VkAabbPositionsKHR) : kDotsVertexBytes);
      ComputeKernel::Binding out_b = part(b, kDotsIndexBytes);
      out_a.binding = geometry == GEOM_AABB ? B_CS_AABBS : B_CS_DOTS_VERTS;
      out_b.binding = B_CS_DOTS_INDICES;
      std::vector<ComputeKernel::Binding> binds = {{B_CS_HAIR_VERTS, &gpu.hair_verts}, {B_CS_SEGMENTS, &gpu.hair_segments}, out_a};
      if (geometry == GEOM_DOTS) binds.push_back(out_b);
      VkDescriptorSet set = kernel->make_set(binds);
      // range.w: the box table's first uint (0: one box per segment; a table never starts at 0)
      HairComputePush push{{gg.offsets.y, nprim, geometry, geometry == GEOM_AABB && gg.info.z > 0 ? gg.info.w : 0u},
                           {geometry == GEOM_AABB ? gg.info.y : 1u, c.first, 0, 0}};
      kernel->dispatch(cmd, set, &push, c.count);
    }
  }
  if (kernel) compute_barrier(cmd, VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                              VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR | VK_ACCESS_SHADER_READ_BIT);
}

void createBottomLevelAS(Context& ctx, const Scene& scene, GpuScene& gpu, VkCommandBuffer cmd, BlasInputs& keep) {
  // Every BLAS is described first, then sized and recorded together with one shared scratch (record_builds).
  // Slots in hair_blas / mesh_blas are made first so that the builds can point at them.
  gpu.hair_blas.assign(gpu.groom_table.size(), AccelStruct{});
  gpu.mesh_blas.assign(scene.meshes.size(), AccelStruct{});
  std::vector<AsBuild> builds;
  builds.reserve(gpu.groom_table.size() + scene.meshes.size());
  Uploader up(ctx);  // the native-LSS index buffers, flushed before `cmd` is submitted
  for (uint32_t g = 0; g < gpu.groom_table.size(); ++g) {
    const GroomData& d = scene.grooms[g];
    const uint32_t geometry = gpu.groom_table[g].info.x;
    const GroomGpu& gg = gpu.groom_table[g];
    const uint32_t nseg = static_cast<uint32_t>(d.segs.size());
    if (nseg == 0) continue;  // (an empty slot: the TLAS skips the groom)
    AsBuild b;
    b.target = &gpu.hair_blas[g];
    VkAccelerationStructureGeometryKHR& geom = b.geom;
    geom.flags = VK_GEOMETRY_OPAQUE_BIT_KHR;
    if (geometry == GEOM_DOTS) {
      const Buffer& vb = gpu.hair_inputs[2 * g];
      const Buffer& ib = gpu.hair_inputs[2 * g + 1];
      geom.geometryType = VK_GEOMETRY_TYPE_TRIANGLES_KHR;
      auto& tri = geom.geometry.triangles;
      tri.sType = VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_TRIANGLES_DATA_KHR;
      tri.vertexFormat = VK_FORMAT_R32G32B32_SFLOAT;
      tri.vertexData.deviceAddress = vb.address;
      tri.vertexStride = 12;
      tri.maxVertex = nseg * 8 - 1;
      tri.indexType = VK_INDEX_TYPE_UINT32;
      tri.indexData.deviceAddress = ib.address;
      b.primitives = nseg * 4;
      b.kind = "dots";
    } else if (geometry == GEOM_AABB) {
      const Buffer& bb = gpu.hair_inputs[2 * g];
      geom.geometryType = VK_GEOMETRY_TYPE_AABBS_KHR;
      geom.geometry.aabbs.sType = VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_AABBS_DATA_KHR;
      geom.geometry.aabbs.data.deviceAddress = bb.address;
      geom.geometry.aabbs.stride = sizeof(VkAabbPositionsKHR);
      b.primitives = gg.info.z > 0 ? gg.info.z : nseg * gg.info.y;
      b.kind = "lss_emulated";
    } else {  // native LSS: float4 (position, radius) per vertex, SUCCESSIVE indexing, live segments only,
              // end caps from geometry.end_caps (lss_geometry)
      const LssGeometry l = lss_geometry(d, scene.end_caps_none());
      if (l.index.empty()) continue;  // every segment dead: nothing to build (the TLAS skips the groom)
      const std::vector<uint32_t>& idx = l.index;
      Buffer ib = make_buffer(ctx, up, idx, kAsInput, "lss indices");
      gpu.input_bytes_hair += ib.size + d.vertices.size() * sizeof(vec4);
      const VkDeviceAddress vaddr = gpu.hair_verts.address + VkDeviceAddress(gg.offsets.x) * sizeof(vec4);
      VkAccelerationStructureGeometryLinearSweptSpheresDataNV& lss = b.lss;
      lss.vertexFormat = VK_FORMAT_R32G32B32_SFLOAT;
      lss.vertexData.deviceAddress = vaddr;
      lss.vertexStride = sizeof(vec4);
      lss.radiusFormat = VK_FORMAT_R32_SFLOAT;
      lss.radiusData.deviceAddress = vaddr + 12;
      lss.radiusStride = sizeof(vec4);
      lss.indexType = VK_INDEX_TYPE_UINT32;
      lss.indexData.deviceAddress = ib.address;
      lss.indexStride = sizeof(uint32_t);
      lss.indexingMode = VK_RAY_TRACING_LSS_INDEXING_MODE_SUCCESSIVE_NV;
      lss.endCapsMode = l.end_caps;
      geom.geometryType = VK_GEOMETRY_TYPE_LINEAR_SWEPT_SPHERES_NV;
      b.is_lss = true;
      keep.buffers.push_back(ib);
      b.primitives = static_cast<uint32_t>(idx.size());
      b.kind = "lss";
    }
    builds.push_back(b);
  }
  uint32_t first_index = 0, first_vertex = 0;
  for (uint32_t k = 0; k < scene.meshes.size(); ++k) {
    const MeshData& m = scene.meshes[k];
    AsBuild b;
    b.target = &gpu.mesh_blas[k];
    VkAccelerationStructureGeometryKHR& geom = b.geom;
    geom.flags = VK_GEOMETRY_OPAQUE_BIT_KHR;
    geom.geometryType = VK_GEOMETRY_TYPE_TRIANGLES_KHR;
    auto& tri = geom.geometry.triangles;
    tri.sType = VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_TRIANGLES_DATA_KHR;
    tri.vertexFormat = VK_FORMAT_R32G32B32_SFLOAT;
    tri.vertexData.deviceAddress = gpu.mesh_verts.address + VkDeviceAddress(first_vertex) * sizeof(vec4);
    tri.vertexStride = sizeof(vec4);
    tri.maxVertex = static_cast<uint32_t>(m.positions.size()) - 1;
    tri.indexType = VK_INDEX_TYPE_UINT32;
    tri.indexData.deviceAddress = gpu.mesh_indices.address + VkDeviceAddress(first_index) * sizeof(uint32_t);
    b.primitives = static_cast<uint32_t>(m.indices.size() / 3);
    b.kind = "mesh";
    builds.push_back(b);
    first_index += static_cast<uint32_t>(m.indices.size());
    first_vertex += static_cast<uint32_t>(m.positions.size());
  }
  up.flush();
  gpu.upload_submits += up.submits();
  record_builds(ctx, cmd, VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR, builds, gpu, keep);
}

uint32_t record_blas_size_queries(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, VkQueryPool pool) {
  std::vector<VkAccelerationStructureKHR> all;
  for (auto* list : {&gpu.hair_blas, &gpu.mesh_blas})
    for (const AccelStruct& a : *list)
      if (a.handle) all.push_back(a.handle);
  if (all.empty()) return 0;
  vkCmdResetQueryPool(cmd, pool, 0, static_cast<uint32_t>(all.size()));  // (each build ended with as_barrier)
  ctx.vkCmdWriteAccelerationStructuresPropertiesKHR(cmd, static_cast<uint32_t>(all.size()), all.data(),
                                                    VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR, pool, 0);
  return static_cast<uint32_t>(all.size());
}

uint32_t record_blas_compaction(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, const std::vector<uint64_t>& sizes,
                                bool force, std::vector<AccelStruct>& keep) {
  uint32_t q = 0, copies = 0;
  for (auto* list : {&gpu.hair_blas, &gpu.mesh_blas}) {
    for (AccelStruct& a : *list) {
      if (!a.handle) continue;
      const uint64_t compact = q < sizes.size() ? sizes[q] : 0;
      ++q;
      if (compact == 0 || (!force && compact >= a.size)) continue;
      AccelStruct c = a;
      c.size = compact;
      create_as_object(ctx, c, VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR);
      VkCopyAccelerationStructureInfoKHR cp{VK_STRUCTURE_TYPE_COPY_ACCELERATION_STRUCTURE_INFO_KHR};
      cp.src = a.handle;
      cp.dst = c.handle;
      cp.mode = VK_COPY_ACCELERATION_STRUCTURE_MODE_COMPACT_KHR;
      ctx.vkCmdCopyAccelerationStructureKHR(cmd, &cp);
      keep.push_back(a);
      a = c;
      ++copies;
    }
  }
  if (copies) as_barrier(cmd);  // the copies before the TLAS build that references them
  return copies;
}

void createTopLevelAS(Context& ctx, GpuScene& gpu, VkCommandBuffer cmd, BlasInputs& keep) {
  std::vector<VkAccelerationStructureInstanceKHR> inst;
  const VkTransformMatrixKHR identity = {{{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}}};
  for (uint32_t g = 0; g < gpu.hair_blas.size(); ++g) {
    if (!gpu.hair_blas[g].handle) continue;
    VkAccelerationStructureInstanceKHR i{};
    i.transform = identity;
    i.instanceCustomIndex = g;
    i.mask = MASK_HAIR;
    const uint32_t geom = gpu.groom_table[g].info.x;
    i.instanceShaderBindingTableRecordOffset = geom == GEOM_DOTS ? HG_HAIR_DOTS : geom == GEOM_AABB ? HG_HAIR_AABB : HG_HAIR_LSS;
    i.flags = VK_GEOMETRY_INSTANCE_TRIANGLE_FACING_CULL_DISABLE_BIT_KHR;
    i.accelerationStructureReference = gpu.hair_blas[g].address;
    inst.push_back(i);
  }
  for (uint32_t m = 0; m < gpu.mesh_blas.size(); ++m) {
    VkAccelerationStructureInstanceKHR i{};
    i.transform = identity;
    i.instanceCustomIndex = HL_MESH_INDEX_BASE + m;
    i.mask = MASK_OPAQUE;
    i.instanceShaderBindingTableRecordOffset = HG_MESH;
    i.flags = VK_GEOMETRY_INSTANCE_TRIANGLE_FACING_CULL_DISABLE_BIT_KHR;
    i.accelerationStructureReference = gpu.mesh_blas[m].address;
    inst.push_back(i);
  }
  {
    Uploader up(ctx);
    gpu.instances = make_buffer(ctx, up, inst, kAsInput, "TLAS instances");
    up.flush();
    gpu.upload_submits += up.submits();
  }
  std::vector<AsBuild> builds(1);
  VkAccelerationStructureGeometryKHR& geom = builds[0].geom;
  geom.geometryType = VK_GEOMETRY_TYPE_INSTANCES_KHR;
  geom.geometry.instances.sType = VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_INSTANCES_DATA_KHR;
  geom.geometry.instances.data.deviceAddress = gpu.instances.address;
  builds[0].primitives = static_cast<uint32_t>(inst.size());
  builds[0].kind = "tlas";
  builds[0].target = &gpu.tlas;
  record_builds(ctx, cmd, VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR, builds, gpu, keep);
}

void destroy_as(Context& ctx, AccelStruct& a) {
  if (a.handle) ctx.vkDestroyAccelerationStructureKHR(ctx.device, a.handle, nullptr);
  ctx.destroy(a.storage);
  a = AccelStruct{};
}

void destroy_gpu_scene(Context& ctx, GpuScene& gpu) {
  for (auto& a : gpu.hair_blas) destroy_as(ctx, a);
  for (auto& a : gpu.mesh_blas) destroy_as(ctx, a);
  destroy_as(ctx, gpu.tlas);
  for (auto& b : gpu.hair_inputs) ctx.destroy(b);
  for (Buffer* b : {&gpu.hair_verts, &gpu.hair_tangents, &gpu.hair_segments, &gpu.grooms, &gpu.materials, &gpu.mesh_verts,
                    &gpu.mesh_normals, &gpu.mesh_indices, &gpu.meshes, &gpu.lights, &gpu.instances})
    ctx.destroy(*b);
}

}  // namespace hl
