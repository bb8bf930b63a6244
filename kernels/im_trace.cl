/* Root finding along a ray: bracketing by sign of (value - T), bisection on the grid's trilinear
 * interpolant, Illinois regula falsi on the true field F, and the default shading. */

inline float3 im_at(im_ray_t r, float t) { return r.o + r.d * t; }

/* g(t) = F(o + t d) - T on the true field. */
inline float im_g(const im_field_t *fld, im_ray_t r, float t)
{
    return im_field(fld, im_at(r, t)) - fld->threshold;
}

/* Trilinear interpolation of the 8 corner values c (x fastest) at u in [0,1]^3. */
inline float im_trilerp(const float c[8], float3 u)
{
    float x00 = mix(c[0], c[1], u.x), x10 = mix(c[2], c[3], u.x);
    float x01 = mix(c[4], c[5], u.x), x11 = mix(c[6], c[7], u.x);
    return mix(mix(x00, x10, u.y), mix(x01, x11, u.y), u.z);
}

/* Illinois regula falsi on the true field inside [a, b] where ga and gb differ in sign, until
 * the bracket is shorter than tol. Keeps the bracket, so it never leaves the interval found.
 * Safeguarded: a step that did not halve the bracket is followed by a bisection, so a field
 * that climbs steeply at one end of the bracket (a support rim next to a strong vertex), where
 * regula falsi crawls, still converges at least at half the rate of bisection. */
inline float im_illinois(const im_field_t *fld, im_ray_t r, float a, float b, float ga, float gb,
                         int iters, float tol, int *cost)
{
    int side = 0;
    int bisect = 0;
    for (int k = 0; k < iters; ++k) {
        float width = b - a;
        float denom = gb - ga;
        float c = denom != 0.0f ? (a * gb - b * ga) / denom : 0.5f * (a + b);
        if (bisect || !(c > a && c < b)) c = 0.5f * (a + b); /* also guards NaN */
        float gc = im_g(fld, r, c);
        ++*cost;
        if ((gc > 0.0f) == (gb > 0.0f)) {
            b = c; gb = gc;
            if (side == -1) ga *= 0.5f;
            side = -1;
        } else {
            a = c; ga = gc;
            if (side == 1) gb *= 0.5f;
            side = 1;
        }
        if (b - a <= tol) break;
        bisect = b - a > 0.5f * width;
    }
    float denom = gb - ga;
    float c = denom != 0.0f ? (a * gb - b * ga) / denom : 0.5f * (a + b);
    return (c >= a && c <= b) ? c : 0.5f * (a + b);
}

/* Moves the interpolant's root t to the true field's. The interpolant differs from F by up to
 * its interpolation error, so the true root may lie on either side of t and outside the
 * substep's bracket: search outward from t, doubling the step (first step `step`, six
 * doublings cover 64 times it), towards the side the sign of F at t points to, then polish
 * the bracket by regula falsi. Returns -1 if F shows no sign change nearby: the interpolant's
 * crossing is spurious (a sub-cell overshoot of the interpolant only). `before` is the sign (1 inside) of the ray before the crossing; the
 * polish stops once the bracket is shorter than `tol` (the secant inside it is then closer). */
inline float im_refine_true(const im_field_t *fld, im_ray_t r, float t, int before, float step,
                            int iters, float tol, int *cost)
{
    float gt = im_g(fld, r, t);
    ++*cost;
    float dir = (gt > 0.0f) == before ? 1.0f : -1.0f;
    float a = t, ga = gt;
    for (int k = 0; k < 7; ++k) {
        float b = t + dir * step;
        float gb = im_g(fld, r, b);
        ++*cost;
        if ((gb > 0.0f) != (ga > 0.0f))
            return dir > 0.0f ? im_illinois(fld, r, a, b, ga, gb, iters, tol, cost)
                              : im_illinois(fld, r, b, a, gb, ga, iters, tol, cost);
        a = b;
        ga = gb;
        step *= 2.0f;
    }
    return -1.0f;
}

/* Bisection on the true field in [a, b], ga the value at a. Returns the bracket's midpoint. */
inline float im_bisect_field(const im_field_t *fld, im_ray_t r, float a, float b, float ga,
                             int iters, int *cost)
{
    int ina = ga > 0.0f;
    for (int k = 0; k < iters; ++k) {
        float m = 0.5f * (a + b);
        float gm = im_g(fld, r, m);
        ++*cost;
        if ((gm > 0.0f) == ina) a = m; else b = m;
    }
    return 0.5f * (a + b);
}

/* The default look: a grey albedo lit by one key light from the camera's upper left, plus a
 * dim ambient term; two-sided, so a camera inside the surface sees its inside lit too. */
inline float4 im_shade(float3 n, float3 d, float3 light)
{
    float3 ns = dot(n, d) > 0.0f ? -n : n;
    float diffuse = fmax(dot(ns, light), 0.0f);
    float facing = fmax(-dot(ns, d), 0.0f);
    float lum = 0.08f + 0.72f * diffuse + 0.12f * facing;
    return (float4)(0.80f * lum, 0.78f * lum, 0.74f * lum, 1.0f);
}

/* The outward unit normal at p: -grad F / |grad F| (inside is F > T). Where the gradient
 * vanishes or overflows (a singular centre, a flat spot) it falls back to facing the ray. */
inline float3 im_normal(const im_field_t *fld, float3 p, float3 d)
{
    float3 g;
    im_field_grad(fld, p, &g);
    float len = length(g);
    if (!(len > 0.0f) || !isfinite(len)) {
        /* rescale before giving up: |g| may overflow float while its direction is fine */
        float m = fmax(fabs(g.x), fmax(fabs(g.y), fabs(g.z)));
        if (!(m > 0.0f) || !isfinite(m)) return -d;
        g /= m;
        len = length(g);
    }
    return -g / len;
}
