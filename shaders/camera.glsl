// Pinhole camera rays and the environment lookup, shared by the ray-generation shaders.
#ifndef HAIRLOOK_CAMERA_GLSL
#define HAIRLOOK_CAMERA_GLSL

// Unit direction through the image position `p` (pixels, origin top-left; p = pixel + 0.5 is the pixel centre).
vec3 camera_direction(vec2 p) {
  vec2 ndc = vec2(2.0 * p.x / float(frame.size.x) - 1.0, 1.0 - 2.0 * p.y / float(frame.size.y));
  return normalize(frame.cam_forward.xyz + ndc.x * frame.cam_right.xyz + ndc.y * frame.cam_up.xyz);
}

vec3 environment_radiance(vec3 dir) {
  if (frame.env_info.x != ENV_LATLONG) return frame.env_radiance.rgb;
  // Lat-long map, +z up, u = 0 at the +x axis turning towards +y, rotated by misc.w about +z.
  const float PI_ = 3.14159265358979;
  float phi = atan(dir.y, dir.x) - frame.misc.w;
  float u = fract(phi / (2.0 * PI_));
  float v = acos(clamp(dir.z, -1.0, 1.0)) / PI_;
  uint w = frame.env_info.y, h = frame.env_info.z;
  vec2 st = vec2(u * float(w) - 0.5, v * float(h) - 0.5);
  ivec2 i0 = ivec2(floor(st));
  vec2 f = st - vec2(i0);
  vec3 c = vec3(0.0);
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      int x = (i0.x + dx + int(w)) % int(w);
      int y = clamp(i0.y + dy, 0, int(h) - 1);
      float wt = (dx == 1 ? f.x : 1.0 - f.x) * (dy == 1 ? f.y : 1.0 - f.y);
      c += wt * env_texels[uint(y) * w + uint(x)].rgb;
    }
  return c * frame.env_radiance.rgb;
}

#endif
