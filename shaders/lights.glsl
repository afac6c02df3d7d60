// Lights (LightGpu, render space): sampling a direction towards a light from a shading point, and finding the
// lights a ray passes through. Lights are emitters without a surface: they cast no shadow on each other or on
// the scene, a ray goes on past them, and camera rays do not see them (Cycles' lights behave alike, except that
// its camera sees a light by default). Library file: the includer declares lights[] and includes sampling.glsl.
//
// Radiance conventions (scene.json, written by hairlook.prepare from the job's watts):
//   directional: irradiance E at normal incidence, spread uniformly over a cone of angular radius acos(w):
//                radiance E / (2 pi (1 - cos)); w = 1 is a delta light;
//   sphere:      radiance L on its surface (radius 0: a point light of intensity I, delta);
//   rect:        radiance L from its front face (direction.xyz) or both faces (direction.w = 1).
#ifndef HAIRLOOK_LIGHTS_GLSL
#define HAIRLOOK_LIGHTS_GLSL

// 1 - cos(theta) for sin(theta) = s, without the cancellation of 1 - sqrt(1 - s^2) at small s.
float one_minus_cos_from_sin2(float s2) {
  return s2 < 1e-4 ? 0.5 * s2 + 0.125 * s2 * s2 : 1.0 - safe_sqrt(1.0 - s2);
}

// Uniform in the cone around +z with 1 - cos(theta_max) = omc, pdf 1 / (2 pi omc).
vec3 sample_cone_omc(vec2 u, float omc) {
  const float one_minus = u.x * omc;  // 1 - cos(theta)
  const float cos_t = 1.0 - one_minus;
  const float sin_t = safe_sqrt(one_minus * (2.0 - one_minus));
  const float phi = TWO_PI * u.y;
  return vec3(sin_t * cos(phi), sin_t * sin(phi), cos_t);
}

bool light_is_delta(LightGpu l) {
  return l.info.x == LIGHT_SPHERE ? l.position.w <= 0.0 : l.info.x == LIGHT_DIRECTIONAL && l.direction.w >= 1.0;
}

// Ray-sphere: the nearest t > 0 (the far one from inside), or -1.
float sphere_hit(vec3 c, float r, vec3 o, vec3 d) {
  const vec3 oc = o - c;
  const float b = dot(oc, d);
  // the discriminant from the ray's closest approach (stable for far spheres: Ray Tracing Gems ch. 7)
  const vec3 q = oc - b * d;
  const float disc = r * r - dot(q, q);
  if (disc < 0.0) return -1.0;
  const float s = sqrt(disc);
  const float cq = dot(oc, oc) - r * r;
  const float t_far = -b + (b <= 0.0 ? s : -s);  // the root of larger magnitude
  const float t_near = t_far != 0.0 ? cq / t_far : 0.0;
  const float t0 = min(t_near, t_far), t1 = max(t_near, t_far);
  return t0 > 0.0 ? t0 : (t1 > 0.0 ? t1 : -1.0);
}

// Samples a direction wi from p towards light l with two uniforms u. Returns the radiance arriving along wi (for a
// delta light: its irradiance at p, with pdf = 0); dist: the distance to the light along wi (1e30 at infinity);
// pdf: the density in solid angle. A zero return means no contribution (p behind a one-sided rect, inside a sphere).
vec3 light_sample(LightGpu l, vec3 p, vec2 u, out vec3 wi, out float dist, out float pdf) {
  wi = vec3(0.0, 0.0, 1.0);
  dist = 1e30;
  pdf = 0.0;
  if (l.info.x == LIGHT_DIRECTIONAL) {
    wi = l.direction.xyz;
    if (l.direction.w >= 1.0) return l.irradiance.rgb;
    vec3 t, b;
    make_frame(wi, t, b);
    const float omc = 1.0 - l.direction.w;
    const vec3 c = sample_cone_omc(u, omc);
    wi = normalize(c.x * t + c.y * b + c.z * wi);
    pdf = 1.0 / (TWO_PI * omc);
    return l.irradiance.rgb * pdf;  // radiance E / solid angle
  }
  if (l.info.x == LIGHT_SPHERE) {
    const vec3 to_c = l.position.xyz - p;
    const float d2 = dot(to_c, to_c);
    const float r = l.position.w;
    if (r <= 0.0) {  // point light: intensity / d^2
      if (!(d2 > 0.0)) return vec3(0.0);
      const float d = sqrt(d2);
      wi = to_c / d;
      dist = d;
      return l.irradiance.rgb / d2;
    }
    if (d2 <= r * r) return vec3(0.0);  // inside the sphere: it emits outwards only
    const float d = sqrt(d2);
    const vec3 axis = to_c / d;
    const float omc = one_minus_cos_from_sin2(r * r / d2);
    vec3 t, b;
    make_frame(axis, t, b);
    const vec3 c = sample_cone_omc(u, omc);
    wi = normalize(c.x * t + c.y * b + c.z * axis);
    float th = sphere_hit(l.position.xyz, r, p, wi);
    if (th <= 0.0) th = d - r;  // a grazing direction that float rounding lets miss: the surface's near side
    dist = th;
    pdf = 1.0 / (TWO_PI * omc);
    return l.irradiance.rgb;
  }
  // rect: a point uniform on its area, the density turned into solid angle
  const vec3 q = l.position.xyz + (2.0 * u.x - 1.0) * l.axis_u.xyz + (2.0 * u.y - 1.0) * l.axis_v.xyz;
  const vec3 to_q = q - p;
  const float d2 = dot(to_q, to_q);
  if (!(d2 > 0.0) || !(l.position.w > 0.0)) return vec3(0.0);
  const float d = sqrt(d2);
  wi = to_q / d;
  const float cos_l = -dot(wi, l.direction.xyz);  // > 0: p sees the front face
  if (cos_l <= 0.0 && l.direction.w < 0.5) return vec3(0.0);
  const float ac = abs(cos_l);
  if (!(ac > 0.0)) return vec3(0.0);
  dist = d;
  pdf = d2 / (ac * l.position.w);
  return l.irradiance.rgb;
}

// Where the ray (o, unit d) passes through light l before tmax: returns the radiance it receives from the light
// (0: it misses, or reaches a face that does not emit) and the density in solid angle with which light_sample
// would have chosen that direction from o. Delta lights are never hit. Directional lights are at infinity: only a
// ray that escapes the scene (tmax = 1e30) reaches them.
vec3 light_hit(LightGpu l, vec3 o, vec3 d, float tmax, out float pdf) {
  pdf = 0.0;
  if (light_is_delta(l)) return vec3(0.0);
  if (l.info.x == LIGHT_DIRECTIONAL) {
    if (tmax < 1e30 || dot(d, l.direction.xyz) < l.direction.w) return vec3(0.0);
    pdf = 1.0 / (TWO_PI * (1.0 - l.direction.w));
    return l.irradiance.rgb * pdf;
  }
  if (l.info.x == LIGHT_SPHERE) {
    const vec3 to_c = l.position.xyz - o;
    const float d2 = dot(to_c, to_c);
    const float r = l.position.w;
    if (d2 <= r * r) return vec3(0.0);  // from inside: no emission inwards
    const float t = sphere_hit(l.position.xyz, r, o, d);
    if (t <= 0.0 || t >= tmax) return vec3(0.0);
    pdf = 1.0 / (TWO_PI * one_minus_cos_from_sin2(r * r / d2));
    return l.irradiance.rgb;
  }
  const vec3 n = l.direction.xyz;
  const float dn = dot(d, n);
  if (dn == 0.0 || !(l.position.w > 0.0)) return vec3(0.0);
  const float t = dot(l.position.xyz - o, n) / dn;
  if (!(t > 0.0) || t >= tmax) return vec3(0.0);
  const vec3 rel = o + t * d - l.position.xyz;
  const float su = dot(rel, l.axis_u.xyz) / dot(l.axis_u.xyz, l.axis_u.xyz);
  const float sv = dot(rel, l.axis_v.xyz) / dot(l.axis_v.xyz, l.axis_v.xyz);
  if (abs(su) > 1.0 || abs(sv) > 1.0) return vec3(0.0);
  if (dn >= 0.0 && l.direction.w < 0.5) return vec3(0.0);  // the back of a one-sided rect
  pdf = t * t / (abs(dn) * l.position.w);
  return l.irradiance.rgb;
}

// The power heuristic's weight a^2 / (a^2 + b^2) for the strategy of density a, as 1 / (1 + (b/a)^2) so that
// the densities of tiny lights (1e30 and more) do not overflow.
float power_heuristic(float a, float b) {
  if (!(a > 0.0)) return 0.0;
  const float r = b / a;
  return 1.0 / (1.0 + r * r);
}

#endif
