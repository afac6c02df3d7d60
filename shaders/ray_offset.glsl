// Ray origins that leave a surface without hitting it again, from the hit's own magnitudes (never a scene-wide
// constant: one huge or far-away object must not change how every other surface is offset).
//
// The float-error-bound approach (Woop et al. / Pharr et al., and "A Fast and Robust Method for Avoiding
// Self-Intersection", Ray Tracing Gems ch. 6): the hit point p is computed from the primitive (closest-hit
// shaders), so its error is bounded by a small multiple of the float epsilon times the magnitudes it was made of,
// and the new origin moves along the normal by a safe multiple of that bound (frame.misc.y, 2^-17 ~ 64 ulps):
//   mesh: |p|_max + dot(|n_g|, sum_i |b_i v_i|)    (the vertices' magnitude along the normal: an axis-aligned
//         ground plane of any size adds only its own height, a tilted one its size along n, as float32 demands);
//   hair: relative to |p|_max, and never more than frame.misc.x (0.1) x the strand's thickness, so that an offset
//         never jumps over a neighbouring fibre; a transmitted ray starts 0.1 x thickness inside the fibre.
// A step that would not change p (underflow next to 0) still moves it by at least one ulp per component
// along n (the integer-ulp step of the same chapter).
#ifndef HAIRLOOK_RAY_OFFSET_GLSL
#define HAIRLOOK_RAY_OFFSET_GLSL

float max3_abs(vec3 v) { return max(abs(v.x), max(abs(v.y), abs(v.z))); }

// p moved by `dist` along the unit vector `n`, and at least one ulp in every component where n is not ~0.
vec3 offset_along(vec3 p, vec3 n, float dist) {
  vec3 q = p + n * dist;
  const ivec3 step = ivec3(sign(n) * vec3(greaterThan(abs(n), vec3(1.0 / 256.0))));
  const vec3 bumped = intBitsToFloat(floatBitsToInt(p) + ivec3(p.x < 0.0 ? -step.x : step.x,
                                                                p.y < 0.0 ? -step.y : step.y,
                                                                p.z < 0.0 ? -step.z : step.z));
  // where the add rounded back to p (dist below an ulp), take the one-ulp step instead
  return mix(q, bumped, equal(q, p));
}

// Origin of a ray leaving the mesh hit p on the side of dir (ng: geometric normal, scale_n: HitPayload.position.w).
vec3 mesh_ray_origin(vec3 p, vec3 ng, vec3 dir, float scale_n) {
  const float d = frame.misc.y * (max3_abs(p) + scale_n);
  return offset_along(p, dot(ng, dir) >= 0.0 ? ng : -ng, d);
}

// Origin of a ray leaving the hair hit p (on the fibre's surface, n its outward normal) in direction dir.
vec3 hair_ray_origin(vec3 p, vec3 n, vec3 dir, float radius, float scale) {
  const float thickness = 2.0 * radius;
  const bool transition = dot(n, dir) <= 0.0;
  if (transition) return p - n * (frame.misc.x * thickness);
  return offset_along(p, n, min(frame.misc.y * max(max3_abs(p), scale), frame.misc.x * thickness));
}

#endif
