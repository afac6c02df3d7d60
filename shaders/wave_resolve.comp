#version 460
#extension GL_GOOGLE_include_directive : require
// The wavefront loop's end: per pixel of the tile, the chunk's samples summed in sample order into the
// accumulation, exactly as pathtrace.rgen sums a batch (a non-finite path sample is dropped and counted, then the
// radiance clamp, then the sum).
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_WV_PATHS, std430) readonly buffer Paths { PathState paths[]; };
layout(set = 0, binding = B_WV_ACCUM, std430) buffer Accum { vec4 accum[]; };
layout(set = 0, binding = B_WV_AOV_ACCUM, std430) buffer AovBlock { AovAccum aov_accum[]; };
layout(set = 0, binding = B_WV_COUNTERS, std430) buffer CountersBlock { RenderCounters counters; };
layout(set = 0, binding = B_WV_ADAPTIVE, std430) buffer AdaptiveBlock { AdaptivePixel adaptive_px[]; };
layout(push_constant) uniform Push { WavePush pc; };

void main() {
  const uint p = pc.mode.w + gl_GlobalInvocationID.x;
  if (p >= pc.size.y) return;
  const float clamp_to = uintBitsToFloat(pc.mode.z);
  // render.adaptive (size.w: the chunk's first sample index; mode.y bit 1): a converged pixel is left as it is
  const bool adaptive = (pc.mode.y & 2u) != 0u;
  if (adaptive && pc.mode.x == 0u && adaptive_px[p].state.y != 0u) return;
  vec3 half_sum = vec3(0.0);
  vec4 sum = vec4(0.0);
  AovAccum aov;
  aov.albedo_rough = vec4(0.0);
  aov.spec_count = vec4(0.0);
  aov.normal = vec4(0.0);
  for (uint s = 0u; s < pc.size.z; ++s) {
    const PathState st = paths[s * pc.size.y + p];
    vec3 L = st.radiance.xyz;
    if (any(isnan(L)) || any(isinf(L))) {
      L = vec3(0.0);
      atomicAdd(counters.counts.x, 1u);
    }
    if (clamp_to > 0.0) L = min(L, vec3(clamp_to));
    sum += vec4(L, st.origin_alpha.w);
    if (((pc.size.w + s) & 1u) == 0u) half_sum += L;
    aov.albedo_rough += st.aov_albedo_rough;
    aov.spec_count += st.aov_spec_count;
    aov.normal += st.aov_normal;
  }
  if (adaptive) {
    if (pc.mode.x != 0u) {
      adaptive_px[p].half_sum = vec4(half_sum, 0.0);
      adaptive_px[p].state = uvec4(pc.size.z, 0u, 0u, 0u);
    } else {
      adaptive_px[p].half_sum.rgb += half_sum;
      adaptive_px[p].state.x += pc.size.z;
    }
  }
  if (pc.mode.x != 0u) {
    accum[p] = sum;
    if ((pc.mode.y & 1u) != 0u) aov_accum[p] = aov;
  } else {
    accum[p] += sum;
    if ((pc.mode.y & 1u) != 0u) {
      aov_accum[p].albedo_rough += aov.albedo_rough;
      aov_accum[p].spec_count += aov.spec_count;
      aov_accum[p].normal += aov.normal;
    }
  }
}
