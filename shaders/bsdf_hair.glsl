// hairlook: hair fibre BSDFs (near-field Chiang 2016 model and its far-field average over h).
// Library file: include-guarded, declares no bindings.
//
// Local frame: x = fibre tangent, the cross-section is the y-z plane. A direction w has longitudinal angle
// theta (sin theta = w.x) and azimuth phi = atan(w.z, w.y). h in [-1, 1] is the offset across the fibre where
// the ray hits (gamma_o = asin h).
//
// f(wo, wi) = sum_p M_p(theta_i | theta_o') A_p(h) N_p(phi) / |cos theta_i|, p = 0 (R), 1 (TT), 2 (TRT),
// 3 (TRRT+ residual, azimuthally uniform). M_p integrates to 1 against cos(theta_i) d theta_i and N_p to 1
// over phi, so sum_p M_p N_p A_p is a solid-angle density times A_p; at sigma_a = 0 the A_p sum to 1 (the
// residual term takes the geometric tail of the higher internal paths), which gives the white furnace.
//
// Sampling picks lobe p with probability a_p / sum a (a_p = channel mean of A_p, no lobe multipliers), draws
// theta_i exactly from M_p and phi exactly from N_p, and the returned pdf is the full mixture
// sum_p (a_p / sum a) M_p N_p, which is what hair_pdf evaluates. The far-field model uses the same pieces at
// fixed Gauss-Legendre nodes h_i, choosing node i with probability w_i / 2; its pdf is the same mixture over
// nodes, so it equals its sampling density too.
//
// Coat (HairParams.coat, fur): the R lobe's longitudinal variance comes from beta_m (1 - coat) (hair_beta_r); the
// lobe stays normalised and the A_p and lobe-selection weights do not change, so the furnace and the pdf
// consistency hold for every coat. Per-strand variation (melanin, roughness) is hair_material.glsl's job.
#ifndef HAIRLOOK_BSDF_HAIR_GLSL
#define HAIRLOOK_BSDF_HAIR_GLSL

#include "host_device.h"
#include "sampling.glsl"

#ifndef HAIR_FAR_FIELD_NODES
#define HAIR_FAR_FIELD_NODES 8
#endif

struct HairParams {
    vec3 sigma_a;     // absorption per unit fibre radius
    float beta_m;     // longitudinal roughness [0, 1]
    float beta_n;     // azimuthal roughness [0, 1]
    float alpha;      // cuticle tilt (radians)
    float eta;        // index of refraction of the fibre
    vec3 lobe_mult;   // R, TT, TRT artistic multipliers (eval only)
    uint model;       // HAIR_MODEL_*
    float coat;       // [0, 1]: the R lobe's longitudinal roughness is beta_m (1 - coat) (see hair_beta_r)
};

HairParams hair_params_from(HairMaterialGpu m)
{
    HairParams p;
    p.sigma_a = max(m.sigma_a.xyz, vec3(0.0));
    p.beta_m = clamp(m.rough.x, 0.0, 1.0);
    p.beta_n = clamp(m.rough.y, 0.0, 1.0);
    p.alpha = m.rough.z;
    p.eta = m.rough.w;
    p.lobe_mult = m.lobe_mult.xyz;
    p.model = m.model.x;
    p.coat = clamp(m.lookdev.x, 0.0, 1.0);
    return p;
}

// Coat (fur's shiny primary reflection): only the R lobe gets the reduced longitudinal roughness
// beta_m (1 - coat), floored at min(beta_m, 0.01) (the schema's smallest roughness) so the lobe stays resolvable
// in float; coat = 0 gives beta_m exactly. M_R stays a normalised density and the A_p are untouched, so the
// energy (furnace) and the eval / pdf / sample consistency are those of the coat-free BSDF.
float hair_beta_r(HairParams p)
{
    return max(p.beta_m * (1.0 - p.coat), min(p.beta_m, 0.01));
}

float hair_long_variance(float beta_m)
{
    float bm = max(beta_m, 1e-3);
    return max(sqr(0.726 * bm + 0.812 * bm * bm + 3.7 * pow(bm, 20.0)), 1e-7);
}

// ---- Gauss-Legendre nodes on [-1, 1] for the far-field average over h -----------------------------------------
#if HAIR_FAR_FIELD_NODES == 4
const float HAIR_GL_H[4] = float[4](-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526);
const float HAIR_GL_W[4] = float[4](0.3478548451374536, 0.6521451548625464, 0.6521451548625464, 0.3478548451374536);
#elif HAIR_FAR_FIELD_NODES == 8
const float HAIR_GL_H[8] = float[8](-0.9602898564975362, -0.7966664774136267, -0.5255324099163290, -0.1834346424956498,
                                    0.1834346424956498, 0.5255324099163290, 0.7966664774136267, 0.9602898564975362);
const float HAIR_GL_W[8] = float[8](0.1012285362903771, 0.2223810344533744, 0.3137066458778869, 0.3626837833783617,
                                    0.3626837833783617, 0.3137066458778869, 0.2223810344533744, 0.1012285362903771);
#elif HAIR_FAR_FIELD_NODES == 16
const float HAIR_GL_H[16] = float[16](-0.9894009349916499, -0.9445750230732326, -0.8656312023878318, -0.7554044083550030,
                                      -0.6178762444026438, -0.4580167776572274, -0.2816035507792589, -0.0950125098376374,
                                      0.0950125098376374, 0.2816035507792589, 0.4580167776572274, 0.6178762444026438,
                                      0.7554044083550030, 0.8656312023878318, 0.9445750230732326, 0.9894009349916499);
const float HAIR_GL_W[16] = float[16](0.0271524594117542, 0.0622535239386475, 0.0951585116824926, 0.1246289712555341,
                                      0.1495959888165767, 0.1691565193950026, 0.1826034150449236, 0.1894506104550686,
                                      0.1894506104550686, 0.1826034150449236, 0.1691565193950026, 0.1495959888165767,
                                      0.1246289712555341, 0.0951585116824926, 0.0622535239386475, 0.0271524594117542);
#else
#error "HAIR_FAR_FIELD_NODES must be 4, 8 or 16"
#endif

// ---- special functions ----------------------------------------------------------------------------------------
// Modified Bessel function of the first kind, order 0, by its power series sum_k (x^2/4)^k / (k!)^2
// (26 terms: accurate to float precision for 0 <= x <= 15).
float hair_i0(float x)
{
    float y = 0.25 * x * x;
    float term = 1.0;
    float sum = 1.0;
    for (int k = 1; k < 26; ++k) {
        term *= y / float(k * k);
        sum += term;
    }
    return sum;
}

// log(I0(x)) - x for x >= 0: series below 15, asymptotic expansion
// I0(x) ~ e^x / sqrt(2 pi x) (1 + 1/(8x) + 9/(128x^2) + 225/(3072x^3)) above (relative error < 3e-6 there).
float hair_log_i0_scaled(float x)
{
    if (x < 15.0) return log(hair_i0(x)) - x;
    float r = 1.0 / x;
    return -0.5 * log(TWO_PI * x) + log(1.0 + r * (0.125 + r * (0.0703125 + r * 0.0732421875)));
}

// Longitudinal lobe (d'Eon et al. 2011): M = exp(-sin_i sin_o / v) I0(cos_i cos_o / v) / (2 v sinh(1/v)),
// a density in theta_i against cos(theta_i) d theta_i. For v <= 0.1 the large exponentials are combined first:
// log M = [log I0(a) - a] + (cos(theta_i + theta_o) - 1) / v - log v - log(1 - exp(-2/v)), a = cos_i cos_o / v,
// and cos(x) - 1 = -sin^2 x / (1 + cos x) avoids cancellation at the lobe peak (theta_i = -theta_o).
float hair_mp(float cos_i, float sin_i, float cos_o, float sin_o, float v)
{
    if (v <= 0.1) {
        float a = cos_i * cos_o / v;
        float cs = cos_i * cos_o - sin_i * sin_o;   // cos(theta_i + theta_o)
        float sn = sin_i * cos_o + cos_i * sin_o;   // sin(theta_i + theta_o)
        float cm1 = (cs > 0.0) ? -(sn * sn) / (1.0 + cs) : cs - 1.0;
        float lg = hair_log_i0_scaled(a) + cm1 / v - log(v) - log(1.0 - exp(-2.0 / v));
        return exp(lg);
    }
    float a = cos_i * cos_o / v;
    float b = sin_i * sin_o / v;
    return exp(-b) * hair_i0(a) / (2.0 * v * sinh(1.0 / v));
}

// Unpolarised dielectric Fresnel reflectance for light arriving from outside at cos_i, relative index eta.
float hair_fresnel(float cos_i, float eta)
{
    cos_i = clamp(cos_i, 0.0, 1.0);
    float sin_t2 = (1.0 - cos_i * cos_i) / (eta * eta);
    if (sin_t2 >= 1.0) return 1.0;                    // total internal reflection (eta < 1)
    float cos_t = safe_sqrt(1.0 - sin_t2);
    float rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    float rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    return clamp(0.5 * (rs * rs + rp * rp), 0.0, 1.0);
}

// Logistic distribution of scale s, trimmed to [-pi, pi] (azimuthal lobe shape).
float hair_logistic_cdf(float x, float s)
{
    float e = exp(-abs(x) / s);
    return (x >= 0.0) ? 1.0 / (1.0 + e) : e / (1.0 + e);
}

float hair_trimmed_logistic(float x, float s)
{
    float e = exp(-abs(x) / s);
    float norm = 1.0 - 2.0 * hair_logistic_cdf(-PI, s);   // CDF(pi) - CDF(-pi)
    return e / (s * sqr(1.0 + e) * norm);
}

// Inverse CDF of the trimmed logistic: x = s log(y / (1 - y)), y = CDF(-pi) + u (CDF(pi) - CDF(-pi)).
float hair_sample_trimmed_logistic(float u, float s)
{
    float ca = hair_logistic_cdf(-PI, s);
    float y = clamp(ca + u * (1.0 - 2.0 * ca), 1e-30, 1.0 - 6e-8);
    return clamp(s * log(y / (1.0 - y)), -PI, PI);
}

float hair_wrap_pi(float x) { return x - TWO_PI * floor((x + PI) * INV_TWO_PI); }

float hair_azimuth(vec3 w) { return (w.y == 0.0 && w.z == 0.0) ? 0.0 : atan(w.z, w.y); }

// ---- per-wo state (independent of h and wi) -----------------------------------------------------------------
struct HairWo {
    float sin_o[4];       // longitudinal sin/cos of theta_o per lobe, cuticle tilt applied for p < 3
    float cos_o[4];       // (|cos|, so the lobe centre stays a unit direction)
    float v[4];           // longitudinal variance per lobe
    float s;              // logistic scale
    float phi_o;
    float eta_prime;      // modified index of the cross-section problem
    float cos_theta_t;    // longitudinal cosine inside the fibre
};

HairWo hair_wo_setup(HairParams p, vec3 wo)
{
    HairWo c;
    float sin_t_o = clamp(wo.x, -1.0, 1.0);
    float cos_t_o = safe_sqrt(1.0 - sin_t_o * sin_t_o);
    c.phi_o = hair_azimuth(wo);

    float eta = max(p.eta, 1e-3);
    c.eta_prime = max(safe_sqrt(eta * eta - sin_t_o * sin_t_o) / max(cos_t_o, 1e-4), 1e-4);
    float sin_theta_t = sin_t_o / eta;
    c.cos_theta_t = max(safe_sqrt(1.0 - sin_theta_t * sin_theta_t), 1e-4);

    float v0 = hair_long_variance(p.beta_m);
    c.v[0] = (p.coat > 0.0) ? hair_long_variance(hair_beta_r(p)) : v0;
    c.v[1] = 0.25 * v0;
    c.v[2] = 4.0 * v0;
    c.v[3] = 4.0 * v0;
    float bn = max(p.beta_n, 1e-3);
    c.s = max(0.626657069 * (0.265 * bn + 1.194 * bn * bn + 5.372 * pow(bn, 22.0)), 1e-5);   // sqrt(pi/8) * ...

    // Cuticle tilt: R centred at theta_o - 2 alpha, TT at theta_o + alpha, TRT at theta_o + 4 alpha.
    float s1 = sin(p.alpha), c1 = cos(p.alpha);
    float s2 = 2.0 * s1 * c1, c2 = c1 * c1 - s1 * s1;
    float s4 = 2.0 * s2 * c2, c4 = c2 * c2 - s2 * s2;
    c.sin_o[0] = sin_t_o * c2 - cos_t_o * s2;
    c.cos_o[0] = abs(cos_t_o * c2 + sin_t_o * s2);
    c.sin_o[1] = sin_t_o * c1 + cos_t_o * s1;
    c.cos_o[1] = abs(cos_t_o * c1 - sin_t_o * s1);
    c.sin_o[2] = sin_t_o * c4 + cos_t_o * s4;
    c.cos_o[2] = abs(cos_t_o * c4 - sin_t_o * s4);
    c.sin_o[3] = sin_t_o;
    c.cos_o[3] = cos_t_o;
    for (int i = 0; i < 3; ++i) {                  // renormalise the (rounded) rotated pairs
        float l = inversesqrt(max(c.sin_o[i] * c.sin_o[i] + c.cos_o[i] * c.cos_o[i], 1e-20));
        c.sin_o[i] *= l;
        c.cos_o[i] *= l;
    }
    return c;
}

// Attenuations A_p and azimuthal centres Phi(p, h) = 2 p gamma_t - 2 gamma_o + p pi at offset h.
void hair_lobes_at(HairParams p, HairWo c, float h, out vec3 A[4], out float Phi[3])
{
    h = clamp(h, -1.0, 1.0);
    float gamma_o = asin(h);
    float cos_gamma_o = safe_sqrt(1.0 - h * h);
    float sin_gamma_t = clamp(h / c.eta_prime, -1.0, 1.0);
    float cos_gamma_t = safe_sqrt(1.0 - sin_gamma_t * sin_gamma_t);
    float gamma_t = asin(sin_gamma_t);

    float cos_theta_o = c.cos_o[3];
    float f = hair_fresnel(cos_theta_o * cos_gamma_o, max(p.eta, 1e-3));
    vec3 T = exp(-p.sigma_a * (2.0 * cos_gamma_t / c.cos_theta_t));

    A[0] = vec3(f);
    A[1] = sqr(1.0 - f) * T;
    A[2] = A[1] * f * T;
    A[3] = A[2] * f * T / max(vec3(1.0) - f * T, vec3(1e-6));

    Phi[0] = -2.0 * gamma_o;
    Phi[1] = 2.0 * gamma_t - 2.0 * gamma_o + PI;
    Phi[2] = 4.0 * gamma_t - 2.0 * gamma_o + TWO_PI;
}

float hair_lobe_weight(vec3 a) { return (a.x + a.y + a.z) * (1.0 / 3.0); }

// Near-field terms at one h for a given wi: fcos = f |cos theta_i| (lobe multipliers applied) and the mixture pdf.
void hair_near_terms(HairParams p, HairWo c, float h, float mp[4], float phi, out vec3 fcos, out float pdf)
{
    vec3 A[4];
    float Phi[3];
    hair_lobes_at(p, c, h, A, Phi);
    float w[4];
    float wsum = 0.0;
    for (int i = 0; i < 4; ++i) { w[i] = hair_lobe_weight(A[i]); wsum += w[i]; }

    float np[4];
    for (int i = 0; i < 3; ++i) np[i] = hair_trimmed_logistic(hair_wrap_pi(phi - Phi[i]), c.s);
    np[3] = INV_TWO_PI;

    fcos = mp[0] * np[0] * A[0] * p.lobe_mult.x
         + mp[1] * np[1] * A[1] * p.lobe_mult.y
         + mp[2] * np[2] * A[2] * p.lobe_mult.z
         + mp[3] * np[3] * A[3];
    pdf = 0.0;
    if (wsum > 0.0) {
        for (int i = 0; i < 4; ++i) pdf += w[i] * mp[i] * np[i];
        pdf /= wsum;
    }
}

// f |cos theta_i| and pdf for both models, sharing the per-wo state.
void hair_eval_pdf_cached(HairParams p, HairWo c, vec3 wi, float h, out vec3 fcos, out float pdf, out float cos_i)
{
    float sin_i = clamp(wi.x, -1.0, 1.0);
    cos_i = safe_sqrt(1.0 - sin_i * sin_i);
    float phi = hair_azimuth(wi) - c.phi_o;
    float mp[4];
    for (int i = 0; i < 4; ++i) mp[i] = hair_mp(cos_i, sin_i, c.cos_o[i], c.sin_o[i], c.v[i]);

    if (p.model == HAIR_MODEL_FAR_FIELD) {
        fcos = vec3(0.0);
        pdf = 0.0;
        for (int n = 0; n < HAIR_FAR_FIELD_NODES; ++n) {
            vec3 fc;
            float pd;
            hair_near_terms(p, c, HAIR_GL_H[n], mp, phi, fc, pd);
            float wn = 0.5 * HAIR_GL_W[n];
            fcos += wn * fc;
            pdf += wn * pd;
        }
    } else {
        hair_near_terms(p, c, h, mp, phi, fcos, pdf);
    }
}

// ---- public API --------------------------------------------------------------------------------------------
vec3 hair_eval(HairParams p, vec3 wo, vec3 wi, float h)
{
    HairWo c = hair_wo_setup(p, wo);
    vec3 fcos;
    float pdf, cos_i;
    hair_eval_pdf_cached(p, c, wi, h, fcos, pdf, cos_i);
    return fcos / max(cos_i, 1e-6);
}

float hair_pdf(HairParams p, vec3 wo, vec3 wi, float h)
{
    HairWo c = hair_wo_setup(p, wo);
    vec3 fcos;
    float pdf, cos_i;
    hair_eval_pdf_cached(p, c, wi, h, fcos, pdf, cos_i);
    return pdf;
}

// f(wo, wi) (no cosine) and the density with which hair_sample draws wi, in one pass.
void hair_eval_pdf(HairParams p, vec3 wo, vec3 wi, float h, out vec3 f, out float pdf)
{
    HairWo c = hair_wo_setup(p, wo);
    vec3 fcos;
    float cos_i;
    hair_eval_pdf_cached(p, c, wi, h, fcos, pdf, cos_i);
    f = fcos / max(cos_i, 1e-6);
}

// u.x: far-field node (then rescaled) and lobe choice; u.y, u.z: longitudinal; u.w: azimuthal.
bool hair_sample(HairParams p, vec3 wo, float h, vec4 u, out vec3 wi, out vec3 weight, out float pdf)
{
    wi = vec3(0.0, 0.0, 1.0);
    weight = vec3(0.0);
    pdf = 0.0;
    HairWo c = hair_wo_setup(p, wo);

    float ux = clamp(u.x, 0.0, 0.99999994);
    float hs = h;
    if (p.model == HAIR_MODEL_FAR_FIELD) {
        int sel = HAIR_FAR_FIELD_NODES - 1;
        float lo = 0.0;
        for (int n = 0; n < HAIR_FAR_FIELD_NODES - 1; ++n) {
            float hi = lo + 0.5 * HAIR_GL_W[n];
            if (ux < hi) { sel = n; break; }
            lo = hi;
        }
        float width = (sel == HAIR_FAR_FIELD_NODES - 1) ? 1.0 - lo : 0.5 * HAIR_GL_W[sel];
        ux = clamp((ux - lo) / width, 0.0, 0.99999994);
        hs = HAIR_GL_H[sel];
    }

    vec3 A[4];
    float Phi[3];
    hair_lobes_at(p, c, hs, A, Phi);
    float w[4];
    float wsum = 0.0;
    for (int i = 0; i < 4; ++i) { w[i] = hair_lobe_weight(A[i]); wsum += w[i]; }
    if (!(wsum > 0.0)) return false;

    int lobe = 3;
    float target = ux * wsum;
    float acc = 0.0;
    for (int i = 0; i < 3; ++i) {
        acc += w[i];
        if (target < acc) { lobe = i; break; }
    }

    // Longitudinal: angle gamma from the lobe centre with 1 - cos gamma = -v log(u + (1 - u) e^{-2/v}),
    // uniform rotation psi around the centre; the centre is at sin = -sin_o, cos = cos_o (mirror of theta_o').
    float v = c.v[lobe];
    float arg = max(u.y + (1.0 - u.y) * exp(-2.0 / v), 1e-37);
    float one_minus = clamp(-v * log(arg), 0.0, 2.0);
    float cos_g = 1.0 - one_minus;
    float sin_g = safe_sqrt(one_minus * (2.0 - one_minus));
    float sin_i = clamp(-cos_g * c.sin_o[lobe] + sin_g * cos(TWO_PI * u.z) * c.cos_o[lobe], -1.0, 1.0);
    float cos_i = safe_sqrt(1.0 - sin_i * sin_i);

    // Azimuthal.
    float dphi = (lobe < 3) ? Phi[lobe] + hair_sample_trimmed_logistic(u.w, c.s) : TWO_PI * u.w;
    float phi_i = c.phi_o + dphi;
    wi = vec3(sin_i, cos_i * cos(phi_i), cos_i * sin(phi_i));

    vec3 fcos;
    float ci;
    hair_eval_pdf_cached(p, c, wi, h, fcos, pdf, ci);
    if (!(pdf > 0.0)) { pdf = 0.0; return false; }
    weight = fcos / pdf;
    return true;
}

// Diffuse-like albedo for the AOV: inverse of the Chiang 2016 colour-to-absorption fit,
// c = exp(-sqrt(sigma_a) * D(beta_n)).
vec3 hair_albedo_approx(HairParams p)
{
    float b = p.beta_n;
    float D = 5.969 - 0.215 * b + 2.532 * b * b - 10.73 * b * b * b + 5.574 * b * b * b * b + 0.245 * b * b * b * b * b;
    return clamp(exp(-sqrt(max(p.sigma_a, vec3(0.0))) * D), vec3(0.0), vec3(1.0));
}

vec3 hair_specular_albedo_approx(HairParams p)
{
    float r = (p.eta - 1.0) / (p.eta + 1.0);
    return vec3(r * r * p.lobe_mult.x);
}

#endif  // HAIRLOOK_BSDF_HAIR_GLSL
