// Lighting tables the renderer builds on the CPU before a render: the lat-long map's importance-sampling
// distribution, and the probabilities with which next-event estimation picks a light or the environment.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "../../shaders/host_device.h"

namespace hl {

// The piecewise-constant 2D distribution of a lat-long map (shaders/envmap.glsl samples it). Its density over a
// texel's cell is proportional to the integral of the bilinearly filtered map's channel mean over that cell (the
// separable weights 1/8, 3/4, 1/8 of the texel and its neighbours, wrapped in u, clamped in v as the lookup is),
// times the solid angle of the row's band (per unit of theta; about sin(theta) at the row's centre). So every direction where the looked-up radiance is above zero has a density
// above zero: sampling the map alone is unbiased. The conditional CDF of each row goes into texels[].w (at each
// texel's right edge), the marginal CDF over rows into `marginal` (at each row's lower edge).
struct EnvDistribution {
  std::vector<float> marginal;  // height entries; empty when the map is black (nothing to sample)
  double integral = 0.0;        // the integral of the filtered channel mean over the sphere (sr), x 1 (no multiplier)
  double build_ms = 0.0;
};

// Builds the distribution of a w x h map in place (texels[].w) and returns its marginal CDF.
EnvDistribution build_env_distribution(std::vector<vec4>& texels, uint32_t w, uint32_t h);

// Power of each light and of the environment as next-event estimation sees them (pbrt's power light sampler):
// directional lights and the environment by the flux they send through the scene's bounding disc (radius
// scene_radius), spheres 4 pi^2 r^2 L (points 4 pi I), rects pi A L per emitting face; each by the channel mean.
// Writes each light's selection probability into irradiance.w and returns the environment's (env_power: the
// environment's flux already computed, 0 when it is not sampled). All zero powers: uniform over the lights.
float assign_light_selection(std::vector<LightGpu>& lights, double env_power, double scene_radius);

// The environment's power for assign_light_selection: pi R^2 times the filtered map's integral times the
// radiance multiplier's channel mean.
double environment_power(const EnvDistribution& d, const float multiplier[3], double scene_radius);

// The flux of one light (W, channel mean), as assign_light_selection weighs it.
double light_power(const LightGpu& l, double scene_radius);

}  // namespace hl
