// hairlook: emulated linear swept sphere ("round cone") intersection for the procedural hair hit group
// (round_cone.rint) and the lss_probe compute shader. Library file: include-guarded, declares no bindings.
//
// Shape. A segment has sphere centres c0 = p0.xyz, c1 = p1.xyz and radii r0 = p0.w, r1 = p1.w. Sweeping the
// sphere with centre c(s) = c0 + s d (d = c1 - c0) and radius r(s) = r0 + s dr (dr = r1 - r0), s in [0, 1],
// gives the convex hull of the two end spheres: a cone frustum tangent to both, closed by the outer caps of
// the two spheres.
//
// Tangency (what u means). A point x lies on the envelope of the family |x - c(s)|^2 = r(s)^2 where the
// s-derivative also vanishes: (x - c(s)) . d + r(s) dr = 0. With w = x - c0 this is linear in s:
//     s(x) = (w . d + r0 dr) / g,      g = |d|^2 - dr^2.
// u = s(x) when 0 <= s(x) <= 1 (the cone part), u = 0 on the outer cap of sphere 0 (s(x) < 0) and u = 1 on
// the outer cap of sphere 1 (s(x) > 1): the centre of the swept sphere that touches x is c(u).
//
// Cone quadric. Substituting s(x) back into |w - s d|^2 = r(s)^2 gives, after simplification,
//     g (|w|^2 - r0^2) - (w . d + r0 dr)^2 = 0,
// which is quadratic along a ray. Everything below is divided by |d|^2 (unit axis n = d / |d|, drn = dr / |d|,
// g' = 1 - drn^2) so that coefficients scale like radius^2 (thin hair far from the origin stays well inside
// float range), and the Lagrange identity |a|^2 |n|^2 - (a . n)^2 = |a x n|^2 replaces the cancelling terms:
//     g' |w x n|^2 - (r0 + drn (w . n))^2 = 0, i.e. with r_o = r0 + drn (w0 . n):
//     A = g' |dir x n|^2 - drn^2 (dir . n)^2
//     B = g' (w0 x n) . (dir x n) - drn (dir . n) r_o                      (half the linear coefficient)
//     C = g' |w0 x n|^2 - r_o^2
// for w(t) = w0 + t dir with a unit dir. Roots are kept when 0 <= s(x) <= 1 (this also drops the mirror nappe,
// where r(s) < 0). Sphere roots are kept on the outer caps only.
//
// Semantics (mirroring hardware LSS): the reported hit is where the ray ENTERS the solid. Because the solid is
// convex, the entry is the smallest root, over the whole line, of all the surface pieces; it is reported when
// tmin < t < tmax. A ray whose origin is inside (entry behind it) therefore reports no hit.
//
// End caps (geometry.end_caps, matching the native API's modes): with caps (END_CAPS_MODE_CHAINED_NV: every strand
// vertex's sphere belongs to one of its segments, so the union over a strand is the union of these capped round
// cones) the solid is the whole hull. Without (END_CAPS_MODE_NONE_NV) the segment is the open cone between its two
// tangency circles: a ray whose entry into the hull lies on a cap sphere misses (it would enter through a missing
// cap; its other crossings are exits from inside, which LSS does not report either), and a hull that is one
// sphere (zero length, one sphere holding the other) has no surface at all.
//
// Robustness: the ray origin is first moved along the ray to its closest approach to the axis (or the projection
// of the segment midpoint when that is ill-defined or beyond the ends), the
// direction is normalised, quadratics use the q = -(B + sign(B) sqrt(disc)) form, sphere discriminants use the
// perpendicular distance, and the piece-validity tests overlap by a small tolerance so seams have no cracks.
#ifndef HAIRLOOK_ROUND_CONE_GLSL
#define HAIRLOOK_ROUND_CONE_GLSL

// Roots of A t^2 + 2 B t + C = 0 (A may be zero or negative). Returns the number of roots found (0..2).
int rc_quadratic(float A, float B, float C, out float t0, out float t1)
{
    t0 = 0.0;
    t1 = 0.0;
    float disc = B * B - A * C;
    if (!(disc >= 0.0)) return 0;
    float q = -(B + (B >= 0.0 ? 1.0 : -1.0) * sqrt(disc));
    if (q == 0.0) {                       // B == 0 and A C == 0
        if (A == 0.0) return 0;           // degenerate (C == 0 as well: the ray lies on the surface)
        t0 = 0.0;                         // then C == 0: double root at 0
        t1 = 0.0;
        return 1;
    }
    t0 = C / q;
    if (A == 0.0) return 1;               // linear: single root C / q = -C / (2 B)
    t1 = q / A;
    return 2;
}

// Roots of |oc + t dir|^2 = r^2 for a unit dir, oc = origin - centre.
int rc_sphere_roots(vec3 oc, vec3 dir, float r, out float t0, out float t1)
{
    t0 = 0.0;
    t1 = 0.0;
    float b = dot(oc, dir);
    vec3 f = oc - b * dir;                // perpendicular offset from the centre to the line
    float disc = (r - length(f)) * (r + length(f));
    if (!(disc >= 0.0)) return 0;
    float c = dot(oc, oc) - r * r;
    float q = -(b + (b >= 0.0 ? 1.0 : -1.0) * sqrt(disc));
    t0 = q;
    t1 = (q != 0.0) ? c / q : q;
    return 2;
}

bool round_cone_intersect(vec3 ro, vec3 rd, float tmin, float tmax, vec4 p0, vec4 p1, bool caps, out float t,
                          out float u)
{
    t = 0.0;
    u = 0.0;
    float r0 = max(p0.w, 0.0);
    float r1 = max(p1.w, 0.0);
    float rd_len2 = dot(rd, rd);
    if (!(rd_len2 > 0.0) || !(r0 > 0.0 || r1 > 0.0)) return false;
    float inv_len = inversesqrt(rd_len2);
    vec3 dir = rd * inv_len;              // unit direction; distances below are in units of |rd| * t

    // Move the origin next to where the ray meets the segment: the ray's closest approach to the axis line when
    // that lies within the segment's slab (long segments: the hit is near it, not near the midpoint), else the
    // projection of the midpoint onto the ray (rays parallel to the axis, or passing beyond an end).
    vec3 axis = p1.xyz - p0.xyz;
    float L = length(axis);
    vec3 mid = 0.5 * (p0.xyz + p1.xyz);
    float t_shift = dot(mid - ro, dir);
    if (L > 0.0) {
        vec3 na = axis / L;
        vec3 m0 = ro - p0.xyz;
        float dn = dot(dir, na);
        float denom = 1.0 - dn * dn;
        if (denom > 1e-6) {
            float tc = (dn * dot(m0, na) - dot(m0, dir)) / denom;
            float sc = dot(m0, na) + tc * dn;           // axial coordinate of that point
            float slack = max(p0.w, p1.w);
            if (sc >= -slack && sc <= L + slack) t_shift = tc;
        }
    }
    vec3 o = ro + t_shift * dir;
    vec3 w0 = o - p0.xyz;
    vec3 w1 = o - p1.xyz;

    float dr = r1 - r0;
    float rmax = max(r0, r1);
    float tol = 1e-6 * L + 1e-4 * rmax;   // overlap of the piece-validity tests (crack-free seams)

    float best = 3.0e38;
    float best_u = 0.0;
    bool found = false;
    bool best_cap = false;                // the nearest root lies on an end sphere
    float ta, tb;

    float drn = (L > 0.0) ? dr / L : 1.0;
    float g = 1.0 - drn * drn;            // g / |d|^2; <= 0 when one sphere contains the other
    if (L <= 1e-6 * rmax || g <= 1e-6) {
        // Zero-length segment or one sphere inside the other: the hull is the larger sphere (no cone: nothing
        // without caps).
        if (!caps) return false;
        bool use0 = r0 >= r1;
        int n = rc_sphere_roots(use0 ? w0 : w1, dir, rmax, ta, tb);
        if (n == 0) return false;
        best = min(ta, tb);
        best_u = use0 ? 0.0 : 1.0;
        found = true;
    } else {
        vec3 n = axis / L;
        float gL = g * L;                 // value of (w . n + r0 drn) at s = 1

        // Cone part.
        vec3 dxn = cross(dir, n);
        vec3 wxn = cross(w0, n);
        float w_n = dot(w0, n);
        float d_n = dot(dir, n);
        // g |w x n|^2 - (r0 + drn (w . n))^2 = 0: the swept radius at the origin's axial position is formed
        // directly, so no term of size |w|^2 cancels (long segments, origins far along the axis).
        float r_o = r0 + drn * w_n;
        float A = g * dot(dxn, dxn) - drn * drn * d_n * d_n;
        float B = g * dot(wxn, dxn) - drn * d_n * r_o;
        float C = g * dot(wxn, wxn) - r_o * r_o;
        int nc = rc_quadratic(A, B, C, ta, tb);
        for (int i = 0; i < nc; ++i) {
            float tc = (i == 0) ? ta : tb;
            float k = w_n + tc * d_n + r0 * drn;      // = s(x) * g * |d|
            // The quadric is a double cone: past a zero-radius end (the apex) its roots lie on the mirror nappe,
            // where the swept radius r0 + s dr would be negative. The seam tolerance must not reach there.
            float r_s = r0 + (k / gL) * dr;
            if (k >= -tol && k <= gL + tol && r_s >= 0.0 && tc < best) {
                best = tc;
                best_u = clamp(k / gL, 0.0, 1.0);
                found = true;
                best_cap = false;
            }
        }

        // Outer cap of sphere 0: (x - c0) . n + r0 drn <= 0.
        if (r0 > 0.0) {
            int ns = rc_sphere_roots(w0, dir, r0, ta, tb);
            for (int i = 0; i < ns; ++i) {
                float ts = (i == 0) ? ta : tb;
                if (w_n + ts * d_n + r0 * drn <= tol && ts < best) {
                    best = ts;
                    best_u = 0.0;
                    found = true;
                    best_cap = true;
                }
            }
        }
        // Outer cap of sphere 1: (x - c1) . n + r1 drn >= 0.
        if (r1 > 0.0) {
            int ns = rc_sphere_roots(w1, dir, r1, ta, tb);
            float w1_n = dot(w1, n);
            for (int i = 0; i < ns; ++i) {
                float ts = (i == 0) ? ta : tb;
                if (w1_n + ts * d_n + r1 * drn >= -tol && ts < best) {
                    best = ts;
                    best_u = 1.0;
                    found = true;
                    best_cap = true;
                }
            }
        }
    }
    if (!found || (best_cap && !caps)) return false;
    float t_hit = (best + t_shift) * inv_len;
    if (!(t_hit > tmin && t_hit < tmax)) return false;
    t = t_hit;
    u = best_u;
    return true;
}

// u of a point on the surface, from the point and the two spheres alone (hair.rchit, for native LSS hits, whose
// reported attribute is not relied on): the tangency parameter s(x) of the header, clamped to [0, 1] (0 or 1 on
// the caps), written like round_cone_intersect's (unit axis, radii difference per unit length), and the larger
// sphere's end where the hull is one sphere.
float round_cone_u_at(vec3 x, vec4 p0, vec4 p1)
{
    float r0 = max(p0.w, 0.0);
    float r1 = max(p1.w, 0.0);
    vec3 axis = p1.xyz - p0.xyz;
    float L = length(axis);
    float rmax = max(r0, r1);
    float drn = (L > 0.0) ? (r1 - r0) / L : 1.0;
    float g = 1.0 - drn * drn;
    if (L <= 1e-6 * rmax || g <= 1e-6 || !(L > 0.0)) return r0 >= r1 ? 0.0 : 1.0;
    float k = dot(x - p0.xyz, axis / L) + r0 * drn;   // = s(x) * g * L
    return clamp(k / (g * L), 0.0, 1.0);
}

// Unit outward normal at a hit with parameter u: away from the centre of the swept sphere that touches the hit.
vec3 round_cone_normal(vec3 hit, vec4 p0, vec4 p1, float u)
{
    vec3 c = mix(p0.xyz, p1.xyz, u);
    vec3 v = hit - c;
    float l2 = dot(v, v);
    if (l2 > 0.0) return v * inversesqrt(l2);
    // Hit exactly at a zero-radius apex: fall back to the axis direction pointing out of that end.
    vec3 axis = p1.xyz - p0.xyz;
    float a2 = dot(axis, axis);
    if (!(a2 > 0.0)) return vec3(0.0, 0.0, 1.0);
    return (u < 0.5 ? -axis : axis) * inversesqrt(a2);
}

#endif  // HAIRLOOK_ROUND_CONE_GLSL
