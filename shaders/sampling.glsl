// hairlook: random numbers, constants and sample warps shared by every shader stage.
// Library file: include-guarded, declares no bindings.
#ifndef HAIRLOOK_SAMPLING_GLSL
#define HAIRLOOK_SAMPLING_GLSL

const float PI      = 3.14159265358979323846;
const float INV_PI  = 0.31830988618379067154;
const float TWO_PI  = 6.28318530717958647692;
const float INV_TWO_PI = 0.15915494309189533577;

float sqr(float x) { return x * x; }
vec3  sqr(vec3 x)  { return x * x; }
float safe_sqrt(float x) { return sqrt(max(x, 0.0)); }
float safe_asin(float x) { return asin(clamp(x, -1.0, 1.0)); }
float safe_acos(float x) { return acos(clamp(x, -1.0, 1.0)); }

// ---- random numbers ----------------------------------------------------------------------------------------
// 32-bit PCG-style integer permutation (LCG step followed by a random-shift xorshift and multiply). Used both
// as a hash to seed a stream and as the output function of the stream.
uint pcg_hash(uint v)
{
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

struct Rng { uint state; };

// Independent stream per (pixel, sample, seed): the state is a hash of all three, each folded in separately
// so that neighbouring pixels / samples do not produce correlated streams.
Rng rng_init(uvec2 pixel, uint sample_index, uint seed)
{
    Rng r;
    uint h = pcg_hash(seed + 0x9E3779B9u);
    h = pcg_hash(h ^ pixel.x);
    h = pcg_hash(h ^ (pixel.y * 0x85EBCA6Bu));
    h = pcg_hash(h ^ (sample_index * 0xC2B2AE35u));
    r.state = h;
    return r;
}

// Uniform in [0, 1): 24 high bits of the next permuted state, so the largest value is 1 - 2^-24 (never 1.0).
float rng_next(inout Rng r)
{
    r.state = r.state * 747796405u + 2891336453u;   // advance the stream (full-period LCG)
    uint word = ((r.state >> ((r.state >> 28u) + 4u)) ^ r.state) * 277803737u;
    word = (word >> 22u) ^ word;
    return float(word >> 8u) * (1.0 / 16777216.0);
}

vec2 rng_next2(inout Rng r)
{
    float a = rng_next(r);
    float b = rng_next(r);
    return vec2(a, b);
}

// ---- warps (all around +z) ---------------------------------------------------------------------------------
// Cosine-weighted hemisphere, pdf = cos(theta) / pi.
vec3 sample_cosine_hemisphere(vec2 u)
{
    float r = sqrt(u.x);
    float phi = TWO_PI * u.y;
    return vec3(r * cos(phi), r * sin(phi), safe_sqrt(1.0 - u.x));
}

// Uniform on the unit sphere, pdf = 1 / (4 pi).
vec3 sample_uniform_sphere(vec2 u)
{
    float z = 1.0 - 2.0 * u.x;
    float r = safe_sqrt(1.0 - z * z);
    float phi = TWO_PI * u.y;
    return vec3(r * cos(phi), r * sin(phi), z);
}

// Uniform in solid angle within the cone cos(theta) >= cos_max around +z, pdf = 1 / (2 pi (1 - cos_max)).
vec3 sample_cone(vec2 u, float cos_max)
{
    float cos_t = 1.0 - u.x * (1.0 - cos_max);
    float sin_t = safe_sqrt((1.0 - cos_t) * (1.0 + cos_t));
    float phi = TWO_PI * u.y;
    return vec3(sin_t * cos(phi), sin_t * sin(phi), cos_t);
}

// Orthonormal basis (t, b, n) from a unit n without branches on n (Duff et al. 2017 construction): the sign
// of n.z selects the hemisphere so that the 1 / (sign + n.z) term never divides by zero (n.z = -1 included).
void make_frame(vec3 n, out vec3 t, out vec3 b)
{
    float s = n.z >= 0.0 ? 1.0 : -1.0;
    float a = -1.0 / (s + n.z);
    float c = n.x * n.y * a;
    t = vec3(1.0 + s * n.x * n.x * a, s * c, -s * n.x);
    b = vec3(c, s + n.y * n.y * a, -n.y);
}

#endif  // HAIRLOOK_SAMPLING_GLSL
