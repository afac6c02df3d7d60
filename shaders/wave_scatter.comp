#version 460
#extension GL_GOOGLE_include_directive : require
// The wavefront loop's counting sort, step 3 of 3: every live slot takes the next place of its key's range
// (wave_scan.comp's offsets) in the order the next wave runs. Within a key the order is whatever the atomics
// give; it does not change any path's result, only which lane runs it.
#include "host_device.h"

layout(local_size_x = 64) in;
layout(set = 0, binding = B_WV_KEYS, std430) readonly buffer Keys { uint keys[]; };
layout(set = 0, binding = B_WV_ORDER, std430) writeonly buffer Order { uint order[]; };
layout(set = 0, binding = B_WV_HIST, std430) buffer Hist { uint hist[]; };
layout(push_constant) uniform Push { WavePush pc; };

void main() {
  const uint i = pc.mode.w + gl_GlobalInvocationID.x;
  if (i >= pc.size.x) return;
  const uint k = keys[i];
  if (k == WAVE_KEY_DEAD) return;
  order[atomicAdd(hist[k], 1u)] = i;
}
