#version 460
#extension GL_EXT_ray_tracing : require
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(location = PAYLOAD_RADIANCE) rayPayloadInEXT HitPayload payload;

void main() {
  payload.normal_t = vec4(0.0, 0.0, 0.0, -1.0);
  payload.ids = uvec4(HIT_NONE, 0u, 0u, 0u);
}
