#version 460
#extension GL_GOOGLE_include_directive : require
// render.adaptive, after a batch: marks the pixels of the tile that have converged (host_device.h AdaptivePixel:
// the two-buffer error of the pixel and of its four neighbours within the tile below the noise threshold, after at
// least min_spp samples). A converged pixel takes no more samples; counts.y counts the pixels as they converge.
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_AD_ACCUM, std430) readonly buffer Accum { vec4 accum[]; };
layout(set = 0, binding = B_AD_PIXELS, std430) buffer Pixels { AdaptivePixel px[]; };
layout(set = 0, binding = B_AD_COUNTERS, std430) buffer CountersBlock { RenderCounters counters; };
layout(push_constant) uniform Push { AdaptivePush pc; };

float pixel_error(uint p) {
  const uint n = px[p].state.x;
  const uint n_even = (n + 1u) / 2u;  // samples 0 .. n - 1 were taken, in order
  if (n < 2u) return 1e30;
  const vec3 I = accum[p].rgb / float(n);
  const vec3 A = px[p].half_sum.rgb / float(n_even);
  const vec3 d = abs(I - A);
  return (d.r + d.g + d.b) / (1e-4 + sqrt(max(I.r + I.g + I.b, 0.0)));
}

void main() {
  const uint p = pc.size.w + gl_GlobalInvocationID.x;
  const uint w = pc.size.x, rows = pc.size.y;
  if (p >= w * rows) return;
  if (px[p].state.y != 0u || px[p].state.x < pc.params.x) return;
  const float threshold = uintBitsToFloat(pc.size.z);
  const uint x = p % w, y = p / w;
  float e = pixel_error(p);
  if (x > 0u) e = max(e, pixel_error(p - 1u));
  if (x + 1u < w) e = max(e, pixel_error(p + 1u));
  if (y > 0u) e = max(e, pixel_error(p - w));
  if (y + 1u < rows) e = max(e, pixel_error(p + w));
  if (e < threshold) {
    px[p].state.y = 1u;
    atomicAdd(counters.counts.y, 1u);
  }
}
