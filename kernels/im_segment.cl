/* Segment tracing (Galin et al. 2020, "Segment Tracing Using Local Lipschitz Bounds"): steps on
 * the true field F that a Lipschitz bound of F along the ray over the segment ahead makes safe.
 * Used by the "segment" method on the whole ray, and by the grid's no-miss mode in the cells
 * whose corners agree but whose bound admits a crossing. */

/* max over q in [qn, qf] of |k'(q)| sqrt(q), bounded by per-falloff shape: |dk/dt| of one term
 * along a unit ray is |k'(q)| |dq/dt| <= |k'(q)| 2 sqrt(q) sqrt(1/R^2). */
inline float im_dk_sqrtq_bound(float qn, float qf, float b)
{
#if IM_FALLOFF == IM_FALLOFF_LINEAR
    return 0.5f; /* k = 1 - sqrt(q): |k'| sqrt(q) = 1/2 */
#elif IM_FALLOFF == IM_FALLOFF_INVERSE_SQUARE
    float q = fmax(qn, IM_Q_FLOOR);
    return rsqrt(q) / q; /* q^-1.5 decreases */
#else
    return fabs(im_dk(qn, b)) * sqrt(qf); /* |k'| decreases in q for soft, wyvill, blinn */
#endif
}

/* max over q in [qn, qf] of 2 q |k''(q)| + |k'(q)|: with q(t) = |o + t d - v|^2 / R^2 along a
 * unit ray, |d2/dt2 k(q(t))| = |k'' q'^2 + k' q''| <= (2 / R^2)(2 q |k''| + |k'|) since
 * q'^2 <= 4 q / R^2 and q'' = 2 / R^2. INFINITY where the slope of a term can jump (linear's
 * centre and rim, inverse_square's floor): no second-order bound there. */
inline float im_d2k_bound(float qn, float qf, float b)
{
#if IM_FALLOFF == IM_FALLOFF_LINEAR
    return INFINITY;
#elif IM_FALLOFF == IM_FALLOFF_SOFT
    float q = clamp(1.0f / 3.0f, qn, qf); /* (1 - q)(3 + 9 q), largest at q = 1/3 */
    return (1.0f - q) * (3.0f + 9.0f * q);
#elif IM_FALLOFF == IM_FALLOFF_WYVILL
    float q = clamp(17.0f / 36.0f, qn, qf); /* (22 + 34 q - 36 q^2) / 9 */
    return (22.0f + q * (34.0f - 36.0f * q)) * (1.0f / 9.0f);
#elif IM_FALLOFF == IM_FALLOFF_BLINN
    float q = clamp(0.5f / b, qn, qf); /* b exp(-b q)(1 + 2 b q), largest at q = 1 / (2 b) */
    return b * exp(-b * q) * (1.0f + 2.0f * b * q);
#else
    return qn > IM_Q_FLOOR ? 5.0f / (qn * qn) : INFINITY; /* 5 / q^2 */
#endif
}

/* Bounds of F over the box [blo, bhi] along any unit direction d with |d|_1 <= l1, from the
 * vertices of `bin` (the box lies in that bin): x, a Lipschitz bound (|F'| <= x), y, a bound on
 * |F''| (INFINITY where none holds). Each term's slope is bounded by its steepest value over
 * the box, the density by the box bounds of im_box_bounds; with noise F = D N gives
 * |F'| <= |D'| max|N| + max|D| |N'| and |F''| <= |D''| max|N| + 2 |D'| |N'| + max|D| |N''|
 * (N's bounds along d grow with |d|_1: l1 = 1 along an axis). Relative slack 1e-4 (1e-3 on
 * F'') covers float32 rounding. */
inline float2 im_box_slope_bounds(const im_field_t *fld, int bin, float3 blo, float3 bhi,
                                  float l1)
{
    float lam = 0.0f, m2 = 0.0f;
#if IM_NOISE
    float dmax = 0.0f;
#endif
    float sh = fld->sharpness;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        /* most of a bin's terms do not reach a short segment: a chunk none of whose terms
         * does is dropped in one vector test, the others' terms are bounded one by one */
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t vqf, vqn = im_chunk_box_q(ch, blo, bhi, &vqf), cut = im_chunk_row(ch, 5);
        vqf = fmin(vqf, cut);
        if (!im_lanes_any(vqn < cut))
            continue;
        const float *qns = (const float *)&vqn, *qfs = (const float *)&vqf;
        for (int l = 0; l < IM_LANES; ++l) {
            float qn = qns[l], qf = qfs[l];
            if (qn >= ch[5 * IM_LANES + l])
                continue;
            float s = fabs(ch[4 * IM_LANES + l]), wl = ch[3 * IM_LANES + l];
            lam += s * 2.0f * sqrt(wl) * im_dk_sqrtq_bound(qn, qf, sh);
            m2 += s * 2.0f * wl * im_d2k_bound(qn, qf, sh);
#if IM_NOISE
            dmax += s * im_k(qn, sh);
#endif
        }
    }
#if IM_NOISE
    float n1 = fld->noise_lip.y * l1;
    float n2 = fld->noise_lip.z + fld->noise_lip.w * fmax(l1 * l1 - 1.0f, 0.0f);
    float nmax = fld->noise_lip.x;
    m2 = m2 * nmax + 2.0f * lam * n1 + dmax * n2;
    lam = lam * nmax + dmax * n1;
#endif
    return (float2)(lam * 1.0001f, m2 * 1.001f);
}

#if IM_NO_MISS && IM_FALLOFF != IM_FALLOFF_LINEAR
/* One-sided bounds of one term's second derivative along an axis, d2k/dx_a^2 = 2 w k'(q) +
 * 4 w^2 d_a^2 k''(q) with 0 <= w d_a^2 <= q, over q in [qn, qf], per unit 2 w: k'' >= 0 for
 * every falloff here (on the support), so it lies in [min k', max (k' + 2 q k'')]. x: the lower
 * bound, y: the upper; INFINITY where inverse_square's floor is reached. */
inline float2 im_d2k_axis_bounds(float qn, float qf, float b)
{
#if IM_FALLOFF == IM_FALLOFF_SOFT
    float q = clamp(0.6f, qn, qf); /* (1 - q)(15 q - 3), largest at q = 0.6 */
    return (float2)(-3.0f * (1.0f - qn) * (1.0f - qn), (1.0f - q) * (15.0f * q - 3.0f));
#elif IM_FALLOFF == IM_FALLOFF_WYVILL
    float q = clamp(0.85f, qn, qf); /* (-22 + 102 q - 60 q^2) / 9, largest at q = 0.85 */
    return (float2)(-22.0f / 9.0f + qn * (34.0f / 9.0f - qn * (12.0f / 9.0f)),
                    (-22.0f + q * (102.0f - 60.0f * q)) * (1.0f / 9.0f));
#elif IM_FALLOFF == IM_FALLOFF_BLINN
    float q = clamp(1.5f / b, qn, qf); /* b exp(-b q)(2 b q - 1), largest at q = 3 / (2 b) */
    return (float2)(-b * exp(-b * qn), b * exp(-b * q) * (2.0f * b * q - 1.0f));
#else
    if (!(qn > IM_Q_FLOOR)) return (float2)(-INFINITY, INFINITY);
    return (float2)(-1.0f / (qn * qn), 3.0f / (qn * qn)); /* k' = -1/q^2, k' + 2q k'' = 3/q^2 */
#endif
}

/* Bounds (lo, hi) of d2F/dx_a^2 over the box [blo, bhi], for every axis a, from the vertices of
 * `bin`: each term by im_d2k_axis_bounds (negative strengths swap its two bounds); with noise
 * F = D N gives F'' = D'' N + 2 D' N' + D N'', with N in [nlo, nhi] and the slope and
 * curvature bounds of im_box_slope_bounds for the rest. Relative slack 1e-3. The trilinear
 * interpolant of F's corners exceeds F by at most (h^2 / 8) hi per axis and falls short of it
 * by at most (h^2 / 8) (-lo): one-sided, so a cell beside a surface made of the convex tails of
 * its terms is not charged their concave cores, nor the reverse. */
inline float2 im_box_curvature(const im_field_t *fld, int bin, float3 blo, float3 bhi,
                               float nlo, float nhi)
{
    float lo = 0.0f, hi = 0.0f;
#if IM_NOISE
    float lam = 0.0f, dmax = 0.0f;
#endif
    float sh = fld->sharpness;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t vqf, vqn = im_chunk_box_q(ch, blo, bhi, &vqf), cut = im_chunk_row(ch, 5);
        vqf = fmin(vqf, cut);
        if (!im_lanes_any(vqn < cut))
            continue;
        const float *qns = (const float *)&vqn, *qfs = (const float *)&vqf;
        for (int l = 0; l < IM_LANES; ++l) {
            float qn = qns[l], qf = qfs[l];
            if (qn >= ch[5 * IM_LANES + l])
                continue;
            float s = ch[4 * IM_LANES + l], w2 = 2.0f * ch[3 * IM_LANES + l];
            float2 d = im_d2k_axis_bounds(qn, qf, sh) * w2;
            lo += s >= 0.0f ? s * d.x : s * d.y;
            hi += s >= 0.0f ? s * d.y : s * d.x;
#if IM_NOISE
            lam += fabs(s) * sqrt(2.0f * w2) * im_dk_sqrtq_bound(qn, qf, sh);
            dmax += fabs(s) * im_k(qn, sh);
#endif
        }
    }
#if IM_NOISE
    float a = lo * nlo, b = lo * nhi, c = hi * nlo, e = hi * nhi;
    float rest = 2.0f * lam * fld->noise_lip.y + dmax * fld->noise_lip.z;
    lo = fmin(fmin(a, b), fmin(c, e)) - rest;
    hi = fmax(fmax(a, b), fmax(c, e)) + rest;
#endif
    return (float2)(lo - 1e-3f * fabs(lo), hi + 1e-3f * fabs(hi));
}
#endif

/* im_box_slope_bounds along the unit ray r over [t0, t1] (the segment lies in `bin`), on the
 * segment's bounding box. */
inline float2 im_segment_bounds(const im_field_t *fld, int bin, im_ray_t r, float t0, float t1)
{
    float3 a = im_at(r, t0), c = im_at(r, t1), ad = fabs(r.d);
    return im_box_slope_bounds(fld, bin, fmin(a, c), fmax(a, c), ad.x + ad.y + ad.z);
}

/* The longest h such that g cannot reach 0 on [t, t + h] given g and its slope at t and
 * |g''| <= m2 there: |g(t + h)| >= |g| + u h - m2 h^2 / 2 with u the slope away from 0. Near a
 * transversal root this is a Newton step short by m2 x^2 / |slope|, so steps close in
 * quadratically where first-order steps shrink by a constant factor. 0 without a bound. */
inline float im_safe_step2(float g, float slope, float m2)
{
    if (!(m2 < INFINITY) || !(fabs(slope) < INFINITY))
        return 0.0f;
    float a = fabs(g), u = g > 0.0f ? slope : -slope;
    float s = sqrt(u * u + 2.0f * m2 * a);
    if (u >= 0.0f)
        return m2 > 0.0f ? (u + s) / m2 : INFINITY;
    return 2.0f * a / (s - u);
}

/* t where the ray leaves the bin holding o + t d (bins are cubes of edge 1 / inv_bin). */
inline float im_bin_exit(const im_field_t *fld, im_ray_t r, float t, int *bin)
{
    float3 p = im_at(r, t);
    int3 c = clamp(convert_int3_rtn(p * fld->inv_bin), (int3)(0), fld->bin_dims.xyz - 1);
    *bin = (c.z * fld->bin_dims.y + c.y) * fld->bin_dims.x + c.x;
    float size = 1.0f / fld->inv_bin;
    float3 lo = convert_float3(c) * size;
    float t0 = -INFINITY, t1 = INFINITY;
    return im_clip_box(r, lo, lo + size, &t0, &t1) ? t1 : t;
}

/* Where F, with g = F - T and its slope at t and |g''| <= m2 on [t, t_seg], has its only root
 * on [t, t_seg] by the second-order model, the end b of an interval [t, b] that holds it and on
 * which F is monotone (|slope| > m2 (b - t), so F' keeps its sign): F's first root after t is
 * in [t, b]. Else t. The model's upper bound |g| + u h + m2 h^2 / 2 (u < 0: heading to 0)
 * reaches 0 by h_up; b is a little beyond for rounding. */
inline float im_monotone_reach(float g, float slope, float m2, float t, float t_seg)
{
    float u = g > 0.0f ? slope : -slope;
    if (!(u < 0.0f) || !(m2 < INFINITY))
        return t;
    float a = fabs(g), disc = u * u - 2.0f * m2 * a;
    if (!(disc > 0.0f))
        return t;
    float h = 2.0f * a / (sqrt(disc) - u) * 1.001f + 1e-6f * fabs(t);
    return (t + h <= t_seg && m2 * h < -u) ? t + h : t;
}

/* The first crossing of F = T on [s->t, tb] starting on side `in` (1: F > T at s->t), or -1
 * with *s at or past tb (the last step may go on up to t_max >= tb: F is proven on one side up
 * to s->t, and so is whatever lies there). Each step is at most the longer of |F - T| / L (L
 * the Lipschitz bound over the segment ahead) and im_safe_step2's second-order safe step (F's
 * slope at the point, the bound on |F''|), so F cannot cross within it; where that is below
 * h_min (a ray grazing the surface) the ray steps h_min and looks at the side: only a pocket
 * thinner than h_min can be missed. A crossing is polished by im_bracket_newton to `tol`
 * (*gn: the normal there). */
inline float im_segment_trace(const im_field_t *fld, im_ray_t r, im_seg_state_t *s, float tb,
                              float t_max, int in, float h_min, int max_steps, int iters,
                              float tol, float4 *gn, int *cost)
{
    float t = s->t, g = s->g, slope = s->slope, delta = s->delta;
    for (int k = 0; k < max_steps && t < tb; ++k) {
        int bin;
        float t_bin = im_bin_exit(fld, r, t, &bin);
        float t_seg = fmin(fmin(t + delta, t_max), fmax(t_bin, t + h_min));
        float2 bound = im_segment_bounds(fld, bin, r, t, t_seg);
        ++*cost;
        float safe = bound.x > 0.0f ? fabs(g) / bound.x : INFINITY;
        safe = fmax(safe, im_safe_step2(g, slope, bound.y));
        float b = im_monotone_reach(g, slope, bound.y, t, t_seg);
        if (b > t + safe) {
            /* F has exactly one root on [t, b], after t + safe: bracket it there */
            float a = t + safe;
            float gb = im_g(fld, r, b), ga = im_g(fld, r, a);
            *cost += 2;
            if ((ga > 0.0f) == in && (gb > 0.0f) != in)
                return im_bracket_newton(fld, r, a, b, ga, gb, iters, tol, gn, cost);
        }
        float step;
        if (safe >= t_seg - t) {
            step = t_seg - t;
            delta *= 2.0f;
        } else {
            step = fmax(safe, h_min);
            delta = fmax(2.0f * safe, h_min);
        }
        float tn = fmin(t + step, t_max);
        float3 grad;
        float gt = im_g_slope(fld, r, tn, &grad, &slope);
        ++*cost;
        if ((gt > 0.0f) != in)
            return im_bracket_newton(fld, r, t, tn, g, gt, iters, tol, gn, cost);
        t = tn;
        g = gt;
    }
    /* max_steps spent short of tb: the state is not at tb, so nothing may go on from it */
    s->t = t < tb ? -INFINITY : t;
    s->g = g;
    s->slope = slope;
    s->delta = delta;
    return -1.0f;
}
