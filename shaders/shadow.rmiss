#version 460
#extension GL_EXT_ray_tracing : require

// Shadow rays are traced with SkipClosestHitShader: reaching the miss shader means the light is visible.
layout(location = 1) rayPayloadInEXT uint light_visible;

void main() { light_visible = 1u; }
