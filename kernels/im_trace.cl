/* Root finding along a ray: the first root of the grid's trilinear interpolant in a cell (a
 * cubic along the ray), Illinois regula falsi on the true field F, bisection for the marcher,
 * and the default shading. */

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

/* A polish's tolerance in t: what the caller asks, but at least IM_T_ULPS float32 steps of t
 * (a bracket narrower than t's resolution rounds to one point: it shows no sign change, and a
 * loop waiting for it to shrink runs to its last iteration). */
inline float im_t_tol(float tol, float t)
{
    return fmax(tol, IM_T_ULPS * FLT_EPSILON * fabs(t));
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

/* g(t), grad F there and its slope along the ray, dg/dt = grad F . d (one gradient evaluation). */
inline float im_g_slope(const im_field_t *fld, im_ray_t r, float t, float3 *grad, float *slope)
{
    float f = im_field_grad(fld, im_at(r, t), grad);
    *slope = dot(*grad, r.d);
    return f - fld->threshold;
}

/* Safeguarded Newton on g inside [a, b] where ga and gb differ in sign: from the secant point,
 * Newton steps on the analytic slope, the bracket kept; a step that would leave the bracket, or
 * follows one that did not halve it, is a bisection. Stops when a Newton step is below tol / 2
 * (the point after it is returned: its error is of the order of that step squared) or the
 * bracket is shorter than tol. *gn becomes (grad F, 1) at the last point evaluated, within
 * about tol of the root: the hit's normal. Used where [a, b] is known to hold F's only root
 * there, so it converges quadratically where regula falsi is superlinear. */
inline float im_bracket_newton(const im_field_t *fld, im_ray_t r, float a, float b, float ga,
                               float gb, int iters, float tol, float4 *gn, int *cost)
{
    tol = im_t_tol(tol, b);
    float denom = gb - ga;
    float x = denom != 0.0f ? (a * gb - b * ga) / denom : 0.5f * (a + b);
    if (!(x > a && x < b)) x = 0.5f * (a + b);
    int b_side = gb > 0.0f;
    int bisect = 0;
    for (int k = 0; k < iters; ++k) {
        float width = b - a;
        float3 grad;
        float sx;
        float gx = im_g_slope(fld, r, x, &grad, &sx);
        ++*cost;
        *gn = (float4)(grad, 1.0f);
        if ((gx > 0.0f) == b_side) b = x; else a = x;
        float xn = x - gx / sx;
        int newton = !bisect && xn > a && xn < b; /* also guards a zero slope and NaN */
        if (newton && fabs(xn - x) <= 0.5f * tol)
            return xn;
        if (b - a <= tol)
            return newton ? xn : 0.5f * (a + b);
        x = newton ? xn : 0.5f * (a + b);
        bisect = b - a > 0.5f * width;
    }
    return x;
}

/* Newton on g from t (g = gt, slope st there), where the crossing lies towards `dir` and the ray
 * is on side `before` until it: at most two steps, each landing within `reach` of t on that side,
 * then the root confirmed by a sign change of g across [x - tol/2, x + tol/2] from `before` to
 * the other side (two evaluations). Returns the secant root of that bracket, or -1 when Newton
 * does not land so (g flat or turning, a step out of reach or backwards, no sign change): the
 * caller's search then runs as if Newton had not been tried, so Newton only ever shortens it.
 * `grad` is grad F at t; *gn becomes (grad F, 1) at the last point Newton evaluated when that
 * is within a few tolerances of the root (the hit's normal, one evaluation saved). */
inline float im_newton_root(const im_field_t *fld, im_ray_t r, float t, float gt, float st,
                            float3 grad, float dir, int before, float reach, float t_min,
                            float tol, float4 *gn, int *cost)
{
    float x = t, gx = gt, sx = st, dx = 0.0f;
    for (int k = 0; k < 2; ++k) {
        dx = -gx / sx;
        if (!(fabs(dx) <= reach)) return -1.0f; /* also a zero slope and NaN */
        x += dx;
        if (!((x - t) * dir > -0.5f * tol && fabs(x - t) <= reach) || x < t_min)
            return -1.0f;
        if (fabs(dx) <= 0.5f * tol || k == 1)
            break;
        gx = im_g_slope(fld, r, x, &grad, &sx);
        ++*cost;
    }
    float a = fmax(x - 0.5f * tol, t_min), b = x + 0.5f * tol;
    float ga = im_g(fld, r, a), gb = im_g(fld, r, b);
    *cost += 2;
    if ((ga > 0.0f) != before || (gb > 0.0f) == before)
        return -1.0f;
    if (fabs(dx) <= 4.0f * tol)
        *gn = (float4)(grad, 1.0f);
    float denom = gb - ga;
    float c = denom != 0.0f ? (a * gb - b * ga) / denom : 0.5f * (a + b);
    return (c >= a && c <= b) ? c : 0.5f * (a + b);
}

/* Moves an interpolant root t to the true field's. The interpolant differs from F by up to its
 * interpolation error over the cell, so the true root may lie on either side of t, outside the
 * cell's segment, by up to that error over the slope of F along the ray: the search window is
 * sized in cells, never from the ray's segment in the cell (a ray that clips a cell's corner has
 * a segment far shorter than the interpolant's error). From t it steps outward, doubling (first
 * step `step`, seven doublings reach 127 times it), first towards the side the sign of F at t
 * points to, then towards the other (F may have crossed and come back before t: a sliver), and
 * polishes the first bracket found by regula falsi. The backward search stops at `t_min` (the
 * ray's start). Returns -1 when F shows no sign change in either window: then the interpolant's
 * crossing is spurious (it overshoots T where F only comes near it). `before` is the sign (1:
 * inside) of the ray before the crossing; the polish stops once the bracket is shorter than `tol`.
 * Newton (im_newton_root) is tried first and the search runs only when it does not land; *gn
 * is then grad F near the root (w = 1), else left as it is. */
inline float im_refine_true(const im_field_t *fld, im_ray_t r, float t, int before, float step,
                            float t_min, int iters, float tol, float4 *gn, int *cost)
{
    tol = im_t_tol(tol, t);
    float st;
    float3 grad;
    float gt = im_g_slope(fld, r, t, &grad, &st);
    ++*cost;
    float first = (gt > 0.0f) == before ? 1.0f : -1.0f;
    /* Newton, within the search's first steps (the interpolant's root is usually far closer
     * to F's than a cell / 8): 4 evaluations where the search and regula falsi take about 9 */
    float xn = im_newton_root(fld, r, t, gt, st, grad, first, before, 4.0f * step, t_min, tol,
                              gn, cost);
    if (xn >= 0.0f)
        return xn;
    for (int pass = 0; pass < 2; ++pass) {
        float dir = pass == 0 ? first : -first;
        float a = t, ga = gt, h = step, b = t;
        for (int k = 0; k < 8; ++k) {
            b = a + dir * h;
            int at_start = dir < 0.0f && b <= t_min;
            if (at_start) b = t_min;
            float gb = im_g(fld, r, b);
            ++*cost;
            if ((gb > 0.0f) != (ga > 0.0f))
                return dir > 0.0f ? im_illinois(fld, r, a, b, ga, gb, iters, tol, cost)
                                  : im_illinois(fld, r, b, a, gb, ga, iters, tol, cost);
            if (at_start) break;
            a = b;
            ga = gb;
            h *= 2.0f;
        }
    }
    return -1.0f;
}

/* The trilinear interpolant of one cell along the segment u(x) = ua + x (ub - ua), x in [0, 1],
 * of its local coordinates, is a cubic c0 + c1 x + c2 x^2 + c3 x^3 (Marmitt et al. 2004).
 * Corners c are x fastest; the segment's ends lie in [0,1]^3, so the coefficients are of the
 * size of the corner values and the cubic is evaluated without cancellation in t. */
inline float4 im_cell_cubic(const float c[8], float3 ua, float3 ub)
{
    float3 du = ub - ua;
    /* along x: four lines A + B x, one per (y, z) edge */
    float A[4], B[4];
    for (int e = 0; e < 4; ++e) {
        A[e] = mix(c[2 * e], c[2 * e + 1], ua.x);
        B[e] = (c[2 * e + 1] - c[2 * e]) * du.x;
    }
    /* along y: two quadratics H0 + H1 x + H2 x^2, one per z face */
    float H0[2], H1[2], H2[2];
    for (int k = 0; k < 2; ++k) {
        float a0 = A[2 * k], a1 = A[2 * k + 1], b0 = B[2 * k], b1 = B[2 * k + 1];
        H0[k] = mix(a0, a1, ua.y);
        H1[k] = mix(b0, b1, ua.y) + (a1 - a0) * du.y;
        H2[k] = (b1 - b0) * du.y;
    }
    /* along z: the cubic */
    return (float4)(mix(H0[0], H0[1], ua.z),
                    mix(H1[0], H1[1], ua.z) + (H0[1] - H0[0]) * du.z,
                    mix(H2[0], H2[1], ua.z) + (H1[1] - H1[0]) * du.z,
                    (H2[1] - H2[0]) * du.z);
}

inline float im_cubic_at(float4 k, float x) { return k.x + x * (k.y + x * (k.z + x * k.w)); }

/* The first x in [x0, 1] where the cubic k changes sign from the side `in` (1: > 0) that the
 * ray carries into it, or -1; *after is then a point just past that root, on the other side.
 * Without a root, *near is where the cubic comes closest to 0, of its interior extrema and the
 * cell's exit (x = 1; the entry is the exit of the cell before), and *gap its |value| there:
 * where the ray grazes the interpolant's surface.
 * A side different from `in` at x0 is a crossing at x0 itself (at x0 = 0: on the cell's entry
 * face). Otherwise [x0, 1] is cut at the cubic's extrema into monotonic pieces, each holding at
 * most one root, and the first piece whose ends differ in side is bisected `iters` times, then
 * closed by a secant step: a cell whose end values share a side but whose cubic dips across T
 * between them is still found. */
inline float im_cubic_first_root(float4 k, int in, float x0, int iters, float *after,
                                 float *near, float *gap)
{
    float flo = im_cubic_at(k, x0);
    *after = x0;
    *near = -1.0f;
    *gap = INFINITY;
    if ((flo > 0.0f) != in) return x0;
    /* extrema: 3 c3 x^2 + 2 c2 x + c1 = 0 (stable quadratic formula), sorted */
    float qa = 3.0f * k.w, qb = 2.0f * k.z, qc = k.y;
    float e0 = 2.0f, e1 = 2.0f;
    if (qa == 0.0f) {
        if (qb != 0.0f) e0 = -qc / qb;
    } else {
        float disc = qb * qb - 4.0f * qa * qc;
        if (disc >= 0.0f) {
            float q = -0.5f * (qb + copysign(sqrt(disc), qb));
            float x1 = q / qa, x2 = q != 0.0f ? qc / q : x1;
            e0 = fmin(x1, x2);
            e1 = fmax(x1, x2);
        }
    }
    float lo = x0;
    for (int piece = 0; piece < 3; ++piece) {
        float hi = piece == 0 ? e0 : (piece == 1 ? e1 : 1.0f);
        if (!(hi > lo && hi <= 1.0f)) continue; /* also drops NaN extrema */
        float fhi = im_cubic_at(k, hi);
        if ((fhi > 0.0f) != in) {
            for (int it = 0; it < iters; ++it) {
                float m = 0.5f * (lo + hi);
                float fm = im_cubic_at(k, m);
                if ((fm > 0.0f) == in) { lo = m; flo = fm; } else { hi = m; fhi = fm; }
            }
            *after = hi;
            float d = fhi - flo;
            float x = d != 0.0f ? lo - flo * (hi - lo) / d : 0.5f * (lo + hi);
            return (x >= lo && x <= hi) ? x : 0.5f * (lo + hi);
        }
        if (fabs(fhi) < *gap) { *near = hi; *gap = fabs(fhi); }
        lo = hi;
        flo = fhi;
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

/* The outward unit normal -g / |g| of a gradient g of F (inside is F > T). Where g vanishes or
 * overflows (a singular centre, a flat spot) it falls back to facing the ray, -d. */
inline float3 im_normal_of(float3 g, float3 d)
{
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

/* The outward unit normal at p, from grad F there. */
inline float3 im_normal(const im_field_t *fld, float3 p, float3 d)
{
    float3 g;
    im_field_grad(fld, p, &g);
    return im_normal_of(g, d);
}
