// The lat-long environment: the bilinear lookup and its importance sampling (the piecewise-constant distribution
// renderer_cpp/src/lighting.cpp builds: each row's conditional CDF in env_texels[].w, the marginal CDF over rows
// in env_marginal[]). Library file: the includer declares env_texels[] (vec4) and env_marginal[] (float) and
// includes sampling.glsl.
//
// Map convention: +z up, u = 0 at the +x axis turning towards +y, v = 0 at +z; the map turned by `rot` radians
// about +z. A direction's density in solid angle is p(u, v) / (2 pi^2 sin theta), p the density over [0, 1]^2.
#ifndef HAIRLOOK_ENVMAP_GLSL
#define HAIRLOOK_ENVMAP_GLSL

vec2 env_uv(vec3 dir, float rot) {
  const float phi = atan(dir.y, dir.x) - rot;
  return vec2(fract(phi * INV_TWO_PI), safe_acos(dir.z) * INV_PI);
}

vec3 env_lookup(vec3 dir, uint w, uint h, float rot) {
  const vec2 uv = env_uv(dir, rot);
  vec2 st = vec2(uv.x * float(w) - 0.5, uv.y * float(h) - 0.5);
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
  return c;
}

// CDF value before entry i of a row (i = 0: 0).
float env_cond_before(uint row, uint i, uint w) { return i == 0u ? 0.0 : env_texels[row * w + i - 1u].w; }
float env_marg_before(uint i) { return i == 0u ? 0.0 : env_marginal[i - 1u]; }

// The density over [0, 1]^2 of the cell (x, y).
float env_cell_pdf(uint x, uint y, uint w, uint h) {
  const float pv = env_marginal[y] - env_marg_before(y);
  const float pu = env_texels[y * w + x].w - env_cond_before(y, x, w);
  return max(pv, 0.0) * max(pu, 0.0) * float(w) * float(h);
}

// Density in solid angle of sampling `dir` by env_sample.
float env_pdf(vec3 dir, uint w, uint h, float rot) {
  const vec2 uv = env_uv(dir, rot);
  const uint x = min(uint(uv.x * float(w)), w - 1u), y = min(uint(uv.y * float(h)), h - 1u);
  const float sin_t = safe_sqrt(1.0 - dir.z * dir.z);
  if (sin_t <= 0.0) return 0.0;
  return env_cell_pdf(x, y, w, h) / (2.0 * PI * PI * sin_t);
}

// A direction drawn from the distribution (u: two uniforms in [0, 1)), with its density in solid angle (0: none).
vec3 env_sample(vec2 u, uint w, uint h, float rot, out float pdf) {
  // the row: the first whose marginal CDF exceeds u.y (binary search), then the texel within it
  uint lo = 0u, hi = h - 1u;
  while (lo < hi) {
    const uint mid = (lo + hi) >> 1u;
    if (env_marginal[mid] > u.y) hi = mid; else lo = mid + 1u;
  }
  const uint y = lo;
  const float m0 = env_marg_before(y), pv = env_marginal[y] - m0;
  lo = 0u;
  hi = w - 1u;
  while (lo < hi) {
    const uint mid = (lo + hi) >> 1u;
    if (env_texels[y * w + mid].w > u.x) hi = mid; else lo = mid + 1u;
  }
  const uint x = lo;
  const float c0 = env_cond_before(y, x, w), pu = env_texels[y * w + x].w - c0;
  const float fy = pv > 0.0 ? clamp((u.y - m0) / pv, 0.0, 1.0) : 0.5;
  const float fx = pu > 0.0 ? clamp((u.x - c0) / pu, 0.0, 1.0) : 0.5;
  const float uu = (float(x) + fx) / float(w), vv = (float(y) + fy) / float(h);
  const float theta = vv * PI, phi = uu * TWO_PI + rot;
  const float sin_t = sin(theta);
  const vec3 dir = vec3(sin_t * cos(phi), sin_t * sin(phi), cos(theta));
  pdf = sin_t > 0.0 ? max(pv, 0.0) * max(pu, 0.0) * float(w) * float(h) / (2.0 * PI * PI * sin_t) : 0.0;
  return dir;
}

#endif
