// One vertex of a path, shared by the path-tracing loop (pathtrace.rgen) and its wavefront form
// (pathtrace_wave.rgen): trace the ray (origin, dir), add what it sees (the environment on a miss; next-event
// estimation to every light at a hit) to L, then either end the path (false) or turn the ray into the next one by
// sampling the BSDF, with its weight in beta (true). Russian roulette ends paths of low throughput once they have
// made frame.path.x bounces. `depth` is the number of bounces so far; the first hit sets alpha and the path's
// bounce limit (max_bounces for hair, max_opaque_bounces for meshes) and adds the first-hit AOVs to `aov`.
// The includer includes common.glsl, camera.glsl, sampling.glsl, bsdf_hair.glsl, hair_material.glsl and
// ray_offset.glsl first.
#ifndef HAIRLOOK_PATH_VERTEX_GLSL
#define HAIRLOOK_PATH_VERTEX_GLSL

layout(location = PAYLOAD_RADIANCE) rayPayloadEXT HitPayload payload;
layout(location = PAYLOAD_SHADOW) rayPayloadEXT uint light_visible;

bool light_unoccluded(vec3 origin, vec3 dir) {
  light_visible = 0u;
  traceRayEXT(tlas, gl_RayFlagsOpaqueEXT | gl_RayFlagsTerminateOnFirstHitEXT | gl_RayFlagsSkipClosestHitShaderEXT,
              MASK_ALL, 0, 0, MISS_SHADOW, origin, 0.0, dir, 1e30, PAYLOAD_SHADOW);
  return light_visible != 0u;
}

// A direction towards light l (a cone for lights with an angular radius) and its irradiance.
vec3 sample_light(uint l, vec2 u, out vec3 wi) {
  LightGpu light = lights[l];
  wi = light.direction.xyz;
  if (light.direction.w < 1.0) {
    vec3 t, b;
    make_frame(wi, t, b);
    vec3 c = sample_cone(u, light.direction.w);
    wi = normalize(c.x * t + c.y * b + c.z * wi);
  }
  return light.irradiance.rgb;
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

bool path_vertex(inout vec3 origin, inout vec3 dir, inout vec3 L, inout vec3 beta, inout float alpha, inout Rng rng,
                 inout uint bounce_limit, const uint depth, const bool write_aovs, inout AovAccum aov) {
  traceRayEXT(tlas, gl_RayFlagsOpaqueEXT, MASK_ALL, 0, 0, MISS_SKY, origin, 0.0, dir, 1e30, PAYLOAD_RADIANCE);
  const uint kind = payload.ids.x;
  if (kind == HIT_NONE) {
    L += beta * environment_radiance(dir);
    return false;
  }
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
    }
    for (uint l = 0u; l < frame.counts.x; ++l) {
      vec3 wi;
      vec3 E = sample_light(l, ul, wi);
      const vec3 wi_l = vec3(dot(wi, fx), dot(wi, fy), dot(wi, fz));
      vec3 f = hair_eval(hp, wo_l, wi_l, h);
      const float cos_i = sqrt(max(0.0, 1.0 - wi_l.x * wi_l.x));
      vec3 c = beta * f * cos_i * E;
      if (max(c.r, max(c.g, c.b)) > 0.0 && light_unoccluded(hair_ray_origin(p, n, wi, radius, p_scale), wi)) L += c;
    }
    if (depth >= bounce_limit) return false;
    vec3 wi_l, weight;
    float pdf;
    if (!hair_sample(hp, wo_l, h, ub, wi_l, weight, pdf)) return false;
    dir = normalize(wi_l.x * fx + wi_l.y * fy + wi_l.z * fz);
    origin = hair_ray_origin(p, n, dir, radius, p_scale);
    beta *= weight;
  } else {
    MeshGpu mesh = meshes[payload.ids.z];
    const vec3 ng = payload.tangent_u.xyz;
    const vec3 albedo = mesh.albedo.rgb;
    if (depth == 0u && write_aovs) {
      aov.albedo_rough += vec4(albedo, 1.0);
      aov.spec_count += vec4(0.0, 0.0, 0.0, 1.0);
    }
    for (uint l = 0u; l < frame.counts.x; ++l) {
      vec3 wi;
      vec3 E = sample_light(l, ul, wi);
      const float cos_i = dot(n, wi);
      if (cos_i <= 0.0 || dot(ng, wi) <= 0.0) continue;
      if (light_unoccluded(mesh_ray_origin(p, ng, wi, p_scale), wi)) L += beta * albedo * INV_PI * cos_i * E;
    }
    if (depth >= bounce_limit) return false;
    vec3 t, b;
    make_frame(n, t, b);
    vec3 c = sample_cosine_hemisphere(ub.xy);
    dir = normalize(c.x * t + c.y * b + c.z * n);
    if (dot(dir, ng) <= 0.0) return false;
    origin = mesh_ray_origin(p, ng, dir, p_scale);
    beta *= albedo;
  }
  return max(beta.r, max(beta.g, beta.b)) > 0.0;
}

#endif
