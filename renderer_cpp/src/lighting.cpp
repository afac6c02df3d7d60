#include "lighting.h"

#include <algorithm>
#include <chrono>
#include <cmath>

namespace hl {

namespace {
constexpr double kPi = 3.14159265358979323846;
double mean3(float a, float b, float c) { return (double(a) + double(b) + double(c)) / 3.0; }
}  // namespace

EnvDistribution build_env_distribution(std::vector<vec4>& texels, uint32_t w, uint32_t h) {
  const auto t0 = std::chrono::steady_clock::now();
  EnvDistribution d;
  if (w == 0 || h == 0 || texels.size() != size_t(w) * h) return d;
  // channel means, then the horizontal pass of the cell integral (wrapped), then the vertical one (clamped)
  std::vector<float> lum(texels.size()), rowf(texels.size());
  for (size_t i = 0; i < texels.size(); ++i) lum[i] = float(mean3(texels[i].x, texels[i].y, texels[i].z));
  for (uint32_t y = 0; y < h; ++y) {
    const float* r = &lum[size_t(y) * w];
    float* o = &rowf[size_t(y) * w];
    for (uint32_t x = 0; x < w; ++x) {
      const uint32_t xl = x == 0 ? w - 1 : x - 1, xr = x + 1 == w ? 0 : x + 1;
      o[x] = 0.125f * r[xl] + 0.75f * r[x] + 0.125f * r[xr];
    }
  }
  std::vector<double> row_sum(h, 0.0);
  std::vector<double> cdf(w);
  for (uint32_t y = 0; y < h; ++y) {
    const float* up = &rowf[size_t(y == 0 ? 0 : y - 1) * w];
    const float* mid = &rowf[size_t(y) * w];
    const float* dn = &rowf[size_t(y + 1 == h ? h - 1 : y + 1) * w];
    // the row band's solid angle per unit of theta: (cos theta0 - cos theta1) / (pi / h), ~sin(theta) of its centre
    const double sin_t = (std::cos(kPi * y / h) - std::cos(kPi * (y + 1.0) / h)) / (kPi / h);
    double acc = 0.0;
    for (uint32_t x = 0; x < w; ++x) {
      acc += (0.125 * up[x] + 0.75 * mid[x] + 0.125 * dn[x]) * sin_t;
      cdf[x] = acc;
    }
    row_sum[y] = acc;
    vec4* t = &texels[size_t(y) * w];
    for (uint32_t x = 0; x < w; ++x)  // a black row: uniform (the marginal never picks it)
      t[x].w = acc > 0.0 ? float(cdf[x] / acc) : float(double(x + 1) / w);
    t[w - 1].w = 1.f;
  }
  double total = 0.0;
  for (double s : row_sum) total += s;
  if (total > 0.0 && std::isfinite(total)) {
    d.marginal.resize(h);
    double acc = 0.0;
    for (uint32_t y = 0; y < h; ++y) {
      acc += row_sum[y];
      d.marginal[y] = float(acc / total);
    }
    d.marginal[h - 1] = 1.f;
    // sum of f * cell solid angle: (2 pi / w) (pi / h) per cell, f already carries sin(theta)
    d.integral = total * (2.0 * kPi / w) * (kPi / h);
  }
  d.build_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return d;
}

double environment_power(const EnvDistribution& d, const float multiplier[3], double scene_radius) {
  return kPi * scene_radius * scene_radius * d.integral * mean3(multiplier[0], multiplier[1], multiplier[2]);
}

double light_power(const LightGpu& l, double scene_radius) {
  const double e = mean3(l.irradiance.x, l.irradiance.y, l.irradiance.z);
  switch (l.info.x) {
    case LIGHT_SPHERE: {
      const double r = l.position.w;
      return r > 0.0 ? 4.0 * kPi * kPi * r * r * e : 4.0 * kPi * e;
    }
    case LIGHT_RECT:
      return kPi * double(l.position.w) * e * (l.direction.w > 0.5f ? 2.0 : 1.0);
    default:
      return kPi * scene_radius * scene_radius * e;
  }
}

float assign_light_selection(std::vector<LightGpu>& lights, double env_power, double scene_radius) {
  std::vector<double> p(lights.size());
  double total = std::isfinite(env_power) ? std::max(env_power, 0.0) : 0.0;
  for (size_t i = 0; i < lights.size(); ++i) {
    const double v = light_power(lights[i], scene_radius);
    p[i] = std::isfinite(v) && v > 0.0 ? v : 0.0;
    total += p[i];
  }
  if (!(total > 0.0)) {  // nothing emits: uniform over the lights (their contributions are zero anyway)
    for (LightGpu& l : lights) l.irradiance.w = 1.f / float(lights.size());
    return lights.empty() && env_power > 0.0 ? 1.f : 0.f;
  }
  for (size_t i = 0; i < lights.size(); ++i) lights[i].irradiance.w = float(p[i] / total);
  return float(std::max(env_power, 0.0) / total);
}

}  // namespace hl
