// One vertex of a path, shared by the path-tracing loop (pathtrace.rgen) and its wavefront form
// (pathtrace_wave.rgen): trace the ray (origin, dir), add what it sees (the environment on a miss; next-event
// estimation to one light or the environment at a hit, picked by power, combined with BSDF sampling by MIS) to L, then either end the path (false) or turn the ray into the next one by
// sampling the BSDF, with its weight in beta (true). Russian roulette ends paths of low throughput once they have
// made frame.path.x bounces. `depth` is the number of bounces so far; the first hit sets alpha and the path's
// bounce limit (max_bounces for hair, max_opaque_bounces for meshes) and adds the first-hit AOVs to `aov`.
// The includer includes common.glsl, camera.glsl, sampling.glsl, bsdf_hair.glsl, hair_material.glsl,
// ray_offset.glsl, envmap.glsl and lights.glsl first.
#ifndef HAIRLOOK_PATH_VERTEX_GLSL
#define HAIRLOOK_PATH_VERTEX_GLSL

layout(location = PAYLOAD_RADIANCE) rayPayloadEXT HitPayload payload;
layout(location = PAYLOAD_SHADOW) rayPayloadEXT uint light_visible;

bool light_unoccluded(vec3 origin, vec3 dir, float tmax) {
  light_visible = 0u;
  traceRayEXT(tlas, gl_RayFlagsOpaqueEXT | gl_RayFlagsTerminateOnFirstHitEXT | gl_RayFlagsSkipClosestHitShaderEXT,
              MASK_ALL, 0, 0, MISS_SHADOW, origin, 0.0, dir, tmax, PAYLOAD_SHADOW);
  return light_visible != 0u;
}

// What a ray that leaves the scene in direction dir receives from the environment (uniform, or the lat-long map
// times its multiplier).
vec3 environment_radiance(vec3 dir) {
  if (frame.env_info.x != ENV_LATLONG) return frame.env_radiance.rgb;
  return env_lookup(dir, frame.env_info.y, frame.env_info.z, frame.misc.w) * frame.env_radiance.rgb;
}

bool env_sampled() { return (frame.config.w & FLAG_ENV_SAMPLING) != 0u; }
float env_select_pdf() { return uintBitsToFloat(frame.env_info.w); }

// One emitter for next-event estimation, picked by power (LightGpu.irradiance.w, the environment's share in
// env_info.w): a light index, or frame.counts.x for the environment; sel its probability. `u` is drawn only when
// there is more than one emitter, so a scene with one light uses the random numbers it always did.
uint pick_emitter(inout Rng rng, out float sel) {
  const uint n = frame.counts.x;
  const uint emitters = n + (env_sampled() ? 1u : 0u);
  if (emitters <= 1u) {
    sel = 1.0;
    return n == 0u ? n : 0u;
  }
  const float u = rng_next(rng);
  float acc = 0.0;
  uint last = n;
  for (uint l = 0u; l < n; ++l) {
    const float p = lights[l].irradiance.w;
    if (p <= 0.0) continue;
    acc += p;
    last = l;
    if (u < acc) {
      sel = p;
      return l;
    }
  }
  if (env_sampled()) {
    sel = env_select_pdf();
    return n;
  }
  sel = last < n ? lights[last].irradiance.w : 1.0;  // (rounding left u above the sum)
  return last;
}

// Next-event estimation's sample from emitter e (picked with probability sel): a direction wi from p, the
// radiance arriving along it (a delta light's irradiance), the distance to the emitter (the shadow ray's extent),
// light_pdf = sel times the density in solid angle the sample was drawn with (0: a delta light), and mis_pdf, the
// same density as a ray that finds the emitter in direction wi computes it (hit_weight): the MIS weights of both
// strategies come from the one function of the direction, so they sum to one even where a device's trigonometry
// moves a sampled direction of the map across a texel's edge.
vec3 emitter_sample(uint e, float sel, vec3 p, vec2 u, out vec3 wi, out float dist, out float light_pdf,
                    out float mis_pdf) {
  if (e == frame.counts.x) {  // the environment
    float pdf;
    wi = env_sample(u, frame.env_info.y, frame.env_info.z, frame.misc.w, pdf);
    dist = 1e30;
    light_pdf = sel * pdf;
    mis_pdf = sel * env_pdf(wi, frame.env_info.y, frame.env_info.z, frame.misc.w);
    if (!(pdf > 0.0)) return vec3(0.0);
    return env_lookup(wi, frame.env_info.y, frame.env_info.z, frame.misc.w) * frame.env_radiance.rgb;
  }
  float pdf;
  const vec3 Le = light_sample(lights[e], p, u, wi, dist, pdf);
  light_pdf = sel * pdf;
  mis_pdf = light_pdf;
  return Le;
}

// The NEE estimate's weight for a sample drawn with density light_pdf (0: a delta light picked with probability
// sel) whose MIS density is mis_pdf, against the BSDF's density bsdf_pdf of it: the division by the sampling
// density and the MIS weight together; 0 where this strategy is not used. At the path's last vertex (`last`) no
// BSDF ray follows under MIS, so next-event estimation alone covers the light that reaches it (weight 1); under
// BSDF sampling alone the last vertex still traces its BSDF ray to find that light (path_vertex), so every
// strategy sums the same paths.
float nee_weight(float sel, float light_pdf, float mis_pdf, float bsdf_pdf, bool last) {
  const uint mode = frame.path.y;
  if (light_pdf <= 0.0) return 1.0 / sel;                // a delta light: next-event estimation only
  if (mode == LIGHT_SAMPLING_BSDF) return 0.0;
  const float w = mode == LIGHT_SAMPLING_LIGHT || last ? 1.0 : power_heuristic(mis_pdf, bsdf_pdf);
  return w / light_pdf;
}

// The weight of what a BSDF-sampled ray (density bsdf_pdf) finds on an emitter whose NEE density is light_pdf.
float hit_weight(float bsdf_pdf, float light_pdf) {
  const uint mode = frame.path.y;
  if (mode == LIGHT_SAMPLING_LIGHT) return 0.0;
  if (mode == LIGHT_SAMPLING_BSDF) return 1.0;
  return power_heuristic(bsdf_pdf, light_pdf);
}

// Hair shading frame: x along the tangent, z the normal made perpendicular to it.
void hair_frame(vec3 tangent, vec3 n, out vec3 x, out vec3 y, out vec3 z) {
  x = tangent;
  z = n - dot(n, x) * x;
  if (dot(z, z) < 1e-12) {
    vec3 tt, bb;
    make_frame(x, tt, bb);
    z = tt;
  }
  z = normalize(z);
  y = cross(z, x);
}

// bsdf_pdf: the density with which the BSDF sampled dir at the previous vertex (0 for a camera ray); it weighs
// what the ray finds on a light or the environment against next-event estimation, and is set for the next ray.
bool path_vertex(inout vec3 origin, inout vec3 dir, inout vec3 L, inout vec3 beta, inout float alpha, inout Rng rng,
                 inout uint bounce_limit, const uint depth, const bool write_aovs, inout AovAccum aov,
                 inout float bsdf_pdf) {
  traceRayEXT(tlas, gl_RayFlagsOpaqueEXT, MASK_ALL, 0, 0, MISS_SKY, origin, 0.0, dir, 1e30, PAYLOAD_RADIANCE);
  const uint kind = payload.ids.x;
  // Lights the ray passed through before what it hit (camera rays do not see lights).
  if (depth > 0u && (frame.config.w & FLAG_AREA_LIGHTS) != 0u) {
    const float t_hit = kind == HIT_NONE ? 1e30 : payload.normal_t.w;
    for (uint l = 0u; l < frame.counts.x; ++l) {
      float pdf;
      const vec3 Le = light_hit(lights[l], origin, dir, t_hit, pdf);
      if (max(Le.r, max(Le.g, Le.b)) > 0.0) L += beta * Le * hit_weight(bsdf_pdf, lights[l].irradiance.w * pdf);
    }
  }
  if (kind == HIT_NONE) {
    float w = 1.0;
    if (depth > 0u && env_sampled())
      w = hit_weight(bsdf_pdf, env_select_pdf() * env_pdf(dir, frame.env_info.y, frame.env_info.z, frame.misc.w));
    if (w > 0.0) L += beta * environment_radiance(dir) * w;
    return false;
  }
  // BSDF sampling alone traces one ray past the last vertex, for the light it finds (above) and nothing else.
  if (depth > bounce_limit) return false;
  const vec3 p = payload.position.xyz;  // from the primitive (ray_offset.glsl)
  const float p_scale = payload.position.w;
  const vec3 n = payload.normal_t.xyz;
  const vec3 wo = -dir;
  if (depth == 0u) {
    alpha = 1.0;
    bounce_limit = kind == HIT_HAIR ? frame.config.y : frame.config.z;
  }
  vec2 ul = rng_next2(rng);
  vec4 ub = vec4(rng_next2(rng), rng_next2(rng));
  // Russian roulette once the path has made frame.path.x bounces (depth = bounces so far): the path goes on
  // with probability q = min(1, sqrt(max throughput)), weighted 1/q, else it ends here before its light
  // sample. Unbiased; sqrt keeps dim paths a little longer than q = max throughput would.
  if (depth >= frame.path.x) {
    const float q = min(1.0, sqrt(max(beta.r, max(beta.g, beta.b))));
    if (rng_next(rng) >= q) return false;
    beta /= q;
  }
  const bool nee = frame.counts.x > 0u || env_sampled();
  const bool last = depth >= bounce_limit;
  // the last vertex ends the path, except under BSDF sampling alone (see nee_weight)
  const bool ends = last && frame.path.y != LIGHT_SAMPLING_BSDF;
  if (kind == HIT_HAIR) {
    SegmentRef seg = hair_segments[payload.ids.y];
    const float u = payload.tangent_u.w;
    const float radius = mix(hair_verts[seg.first_vertex].w, hair_verts[seg.first_vertex + 1u].w, u);
    GroomGpu groom = grooms[payload.ids.z];
    HairParams hp = hair_params_at(hair_materials[groom.offsets.w], seg.strand, seg.groom,
                                   mix(hair_tangents[seg.first_vertex].w, hair_tangents[seg.first_vertex + 1u].w, u));
    vec3 fx, fy, fz;
    hair_frame(payload.tangent_u.xyz, n, fx, fy, fz);
    const vec3 wo_l = vec3(dot(wo, fx), dot(wo, fy), dot(wo, fz));
    const float h = 2.0 * rng_next(rng) - 1.0;
    if (depth == 0u && write_aovs) {
      aov.albedo_rough += vec4(hair_albedo_approx(hp), hp.beta_m);
      aov.spec_count += vec4(hair_specular_albedo_approx(hp), 1.0);
      aov.normal += vec4(n, 0.0);
    }
    if (nee) {
      float sel, light_pdf, mis_pdf, dist;
      vec3 wi;
      const uint e = pick_emitter(rng, sel);
      const vec3 Le = emitter_sample(e, sel, p, ul, wi, dist, light_pdf, mis_pdf);
      if (max(Le.r, max(Le.g, Le.b)) > 0.0) {
        const vec3 wi_l = vec3(dot(wi, fx), dot(wi, fy), dot(wi, fz));
        vec3 f;
        float pdf_b;
        hair_eval_pdf(hp, wo_l, wi_l, h, f, pdf_b);
        const float cos_i = sqrt(max(0.0, 1.0 - wi_l.x * wi_l.x));
        const vec3 c = beta * f * cos_i * Le * nee_weight(sel, light_pdf, mis_pdf, pdf_b, last);
        if (max(c.r, max(c.g, c.b)) > 0.0 &&
            light_unoccluded(hair_ray_origin(p, n, wi, radius, p_scale), wi, dist < 1e30 ? dist * 0.9999 : 1e30))
          L += c;
      }
    }
    if (ends) return false;
    vec3 wi_l, weight;
    float pdf;
    if (!hair_sample(hp, wo_l, h, ub, wi_l, weight, pdf)) return false;
    dir = normalize(wi_l.x * fx + wi_l.y * fy + wi_l.z * fz);
    origin = hair_ray_origin(p, n, dir, radius, p_scale);
    beta *= weight;
    bsdf_pdf = pdf;
  } else {
    MeshGpu mesh = meshes[payload.ids.z];
    const vec3 ng = payload.tangent_u.xyz;
    const vec3 albedo = mesh.albedo.rgb;
    if (depth == 0u && write_aovs) {
      aov.albedo_rough += vec4(albedo, 1.0);
      aov.spec_count += vec4(0.0, 0.0, 0.0, 1.0);
      aov.normal += vec4(n, 0.0);
    }
    if (nee) {
      float sel, light_pdf, mis_pdf, dist;
      vec3 wi;
      const uint e = pick_emitter(rng, sel);
      const vec3 Le = emitter_sample(e, sel, p, ul, wi, dist, light_pdf, mis_pdf);
      const float cos_i = dot(n, wi);
      if (max(Le.r, max(Le.g, Le.b)) > 0.0 && cos_i > 0.0 && dot(ng, wi) > 0.0) {
        const vec3 c = beta * albedo * INV_PI * cos_i * Le * nee_weight(sel, light_pdf, mis_pdf, cos_i * INV_PI, last);
        if (max(c.r, max(c.g, c.b)) > 0.0 &&
            light_unoccluded(mesh_ray_origin(p, ng, wi, p_scale), wi, dist < 1e30 ? dist * 0.9999 : 1e30))
          L += c;
      }
    }
    if (ends) return false;
    vec3 t, b;
    make_frame(n, t, b);
    vec3 c = sample_cosine_hemisphere(ub.xy);
    dir = normalize(c.x * t + c.y * b + c.z * n);
    if (dot(dir, ng) <= 0.0) return false;
    origin = mesh_ray_origin(p, ng, dir, p_scale);
    beta *= albedo;
    bsdf_pdf = c.z * INV_PI;
  }
  return max(beta.r, max(beta.g, beta.b)) > 0.0;
}

#endif
