// Pinhole camera rays, shared by the ray-generation shaders.
#ifndef HAIRLOOK_CAMERA_GLSL
#define HAIRLOOK_CAMERA_GLSL

// Unit direction through the image position `p` (pixels, origin top-left; p = pixel + 0.5 is the pixel centre).
vec3 camera_direction(vec2 p) {
  vec2 ndc = vec2(2.0 * p.x / float(frame.size.x) - 1.0, 1.0 - 2.0 * p.y / float(frame.size.y));
  return normalize(frame.cam_forward.xyz + ndc.x * frame.cam_right.xyz + ndc.y * frame.cam_up.xyz);
}

#endif
