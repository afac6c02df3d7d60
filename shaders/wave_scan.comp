#version 460
#extension GL_GOOGLE_include_directive : require
// The wavefront loop's counting sort, step 2 of 3 (pathtrace_wave.rgen counted the live rays per key): one
// workgroup turns the counts into exclusive offsets in place, writes the number of live rays after the last key
// and the next wave's launch size (rows of WAVE_LAUNCH_WIDTH) for vkCmdTraceRaysIndirectKHR.
#include "host_device.h"

layout(local_size_x = 256) in;
layout(set = 0, binding = B_WV_HIST, std430) buffer Hist { uint hist[]; };
layout(set = 0, binding = B_WV_INDIRECT, std430) writeonly buffer Indirect { uint launch[3]; };
layout(push_constant) uniform Push { WavePush pc; };

shared uint part[256];

void main() {
  const uint n = WAVE_KEYS;
  const uint t = gl_LocalInvocationID.x;
  const uint per = (n + 255u) / 256u;
  const uint b0 = min(n, t * per), b1 = min(n, b0 + per);
  uint s = 0u;
  for (uint k = b0; k < b1; ++k) s += hist[k];
  part[t] = s;
  barrier();
  // inclusive scan of the 256 partial sums (Hillis-Steele)
  for (uint d = 1u; d < 256u; d <<= 1u) {
    const uint v = t >= d ? part[t - d] : 0u;
    barrier();
    part[t] += v;
    barrier();
  }
  uint run = t == 0u ? 0u : part[t - 1u];
  for (uint k = b0; k < b1; ++k) {
    const uint c = hist[k];
    hist[k] = run;
    run += c;
  }
  if (t == 255u) {
    const uint live = part[255];
    hist[n] = live;
    launch[0] = clamp(live, 1u, WAVE_LAUNCH_WIDTH);  // (no live path: one invocation, which returns)
    launch[1] = max(1u, (live + WAVE_LAUNCH_WIDTH - 1u) / WAVE_LAUNCH_WIDTH);
    launch[2] = 1u;
  }
}
