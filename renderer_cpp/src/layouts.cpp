// `hairpt layouts --json`: the byte layout of the host_device.h records that tools outside the renderer write or
// read raw (the BSDF probe's materials, queries and results), and the constants they use, so that the Python side
// builds its numpy dtypes from the structs themselves instead of restating them. Offsets and sizes come from the
// compiler; each list below must cover its struct exactly (a static_assert sums the members).
#include "layouts.h"

#include <cstddef>
#include <string>
#include <type_traits>

#include "../../shaders/host_device.h"

namespace hl {
namespace {

template <class T>
nlohmann::json member(const char* name, size_t offset) {
  nlohmann::json m = {{"name", name}, {"offset", offset}};
  if constexpr (std::is_same_v<T, vec4>) {
    m["type"] = "f4", m["count"] = 4;
  } else if constexpr (std::is_same_v<T, uvec4>) {
    m["type"] = "u4", m["count"] = 4;
  } else if constexpr (std::is_same_v<T, float>) {
    m["type"] = "f4", m["count"] = 1;
  } else {
    static_assert(std::is_same_v<T, uint32_t>, "a layout member must be vec4, uvec4, float or uint");
    m["type"] = "u4", m["count"] = 1;
  }
  return m;
}

#define HL_MEMBER(S, f) member<decltype(S::f)>(#f, offsetof(S, f))
#define HL_SIZE(S, f) sizeof(decltype(S::f))

}  // namespace

nlohmann::json layouts_json() {
  nlohmann::json structs;
  structs["HairMaterialGpu"] = {
      {"size", sizeof(HairMaterialGpu)},
      {"fields", {HL_MEMBER(HairMaterialGpu, sigma_a), HL_MEMBER(HairMaterialGpu, rough),
                  HL_MEMBER(HairMaterialGpu, lobe_mult), HL_MEMBER(HairMaterialGpu, model),
                  HL_MEMBER(HairMaterialGpu, melanin), HL_MEMBER(HairMaterialGpu, tint_sigma_a),
                  HL_MEMBER(HairMaterialGpu, lookdev)}}};
  static_assert(HL_SIZE(HairMaterialGpu, sigma_a) + HL_SIZE(HairMaterialGpu, rough) +
                        HL_SIZE(HairMaterialGpu, lobe_mult) + HL_SIZE(HairMaterialGpu, model) +
                        HL_SIZE(HairMaterialGpu, melanin) + HL_SIZE(HairMaterialGpu, tint_sigma_a) +
                        HL_SIZE(HairMaterialGpu, lookdev) ==
                    sizeof(HairMaterialGpu),
                "layouts.cpp: HairMaterialGpu's member list is not complete");
  structs["BsdfProbeIn"] = {
      {"size", sizeof(BsdfProbeIn)},
      {"fields", {HL_MEMBER(BsdfProbeIn, wo_h), HL_MEMBER(BsdfProbeIn, wi), HL_MEMBER(BsdfProbeIn, u),
                  HL_MEMBER(BsdfProbeIn, mode)}}};
  static_assert(HL_SIZE(BsdfProbeIn, wo_h) + HL_SIZE(BsdfProbeIn, wi) + HL_SIZE(BsdfProbeIn, u) +
                        HL_SIZE(BsdfProbeIn, mode) ==
                    sizeof(BsdfProbeIn),
                "layouts.cpp: BsdfProbeIn's member list is not complete");
  structs["BsdfProbeOut"] = {
      {"size", sizeof(BsdfProbeOut)},
      {"fields", {HL_MEMBER(BsdfProbeOut, f_pdf), HL_MEMBER(BsdfProbeOut, wi_valid),
                  HL_MEMBER(BsdfProbeOut, weight_pdf), HL_MEMBER(BsdfProbeOut, albedo)}}};
  static_assert(HL_SIZE(BsdfProbeOut, f_pdf) + HL_SIZE(BsdfProbeOut, wi_valid) + HL_SIZE(BsdfProbeOut, weight_pdf) +
                        HL_SIZE(BsdfProbeOut, albedo) ==
                    sizeof(BsdfProbeOut),
                "layouts.cpp: BsdfProbeOut's member list is not complete");
  structs["EnvProbeIn"] = {{"size", sizeof(EnvProbeIn)},
                           {"fields", {HL_MEMBER(EnvProbeIn, q), HL_MEMBER(EnvProbeIn, mode)}}};
  static_assert(HL_SIZE(EnvProbeIn, q) + HL_SIZE(EnvProbeIn, mode) == sizeof(EnvProbeIn),
                "layouts.cpp: EnvProbeIn's member list is not complete");
  structs["EnvProbeOut"] = {{"size", sizeof(EnvProbeOut)},
                            {"fields", {HL_MEMBER(EnvProbeOut, dir_pdf), HL_MEMBER(EnvProbeOut, radiance_pdf)}}};
  static_assert(HL_SIZE(EnvProbeOut, dir_pdf) + HL_SIZE(EnvProbeOut, radiance_pdf) == sizeof(EnvProbeOut),
                "layouts.cpp: EnvProbeOut's member list is not complete");
  const nlohmann::json constants = {{"HAIR_MODEL_CHIANG", HAIR_MODEL_CHIANG},
                                    {"HAIR_MODEL_FAR_FIELD", HAIR_MODEL_FAR_FIELD},
                                    {"HAIR_FLAG_VARY_MELANIN", HAIR_FLAG_VARY_MELANIN}};
  return {{"version", 1}, {"structs", structs}, {"constants", constants}};
}

}  // namespace hl
