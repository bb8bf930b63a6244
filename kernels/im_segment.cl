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
    return pow(fmax(qn, IM_Q_FLOOR), -1.5f); /* q^-1.5 decreases */
#else
    return fabs(im_dk(qn, b)) * sqrt(qf); /* |k'| decreases in q for soft, wyvill, blinn */
#endif
}

/* A Lipschitz bound of F along the unit ray r over [t0, t1], from the vertices of `bin` (the
 * segment lies in that bin). Each term is bounded over the segment's bounding box: its slope by
 * its steepest value, the density by the box bounds of im_box_bounds; with noise F = D N gives
 * |F'| <= |D'| max|N| + max|D| |N'|. Relative slack 1e-4 covers float32 rounding. */
inline float im_lipschitz(const im_field_t *fld, int bin, im_ray_t r, float t0, float t1)
{
    float3 a = im_at(r, t0), c = im_at(r, t1);
    float3 blo = fmin(a, c), bhi = fmax(a, c);
    float lam = 0.0f;
#if IM_NOISE
    float dmax = 0.0f;
#endif
    int end = fld->bin_start[bin + 1];
    for (int i = fld->bin_start[bin]; i < end; ++i) {
        float4 v = fld->vtx[i];
        float2 sq = fld->vsq[i];
        float qf, qn = im_box_q(v, blo, bhi, &qf);
        if (qn >= sq.y)
            continue;
        qf = fmin(qf, sq.y);
        lam += fabs(sq.x) * 2.0f * sqrt(v.w) * im_dk_sqrtq_bound(qn, qf, fld->sharpness);
#if IM_NOISE
        dmax += fabs(sq.x) * im_k(qn, fld->sharpness);
#endif
    }
#if IM_NOISE
    float3 ad = fabs(r.d);
    lam = lam * fld->noise_lip.x + dmax * fld->noise_lip.y * (ad.x + ad.y + ad.z);
#endif
    return lam * 1.0001f;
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

/* The first crossing of F = T on [ta, tb] starting on side `in` (1: F > T at ta), or -1.
 * Each step is at most |F - T| / L with L the Lipschitz bound over the segment ahead, so F
 * cannot cross within it; where that is below h_min (a ray grazing the surface) the ray steps
 * h_min and looks at the side: only a pocket thinner than h_min can be missed. `delta` is the
 * first segment tried; a crossing is polished by regula falsi to `tol`. */
inline float im_segment_trace(const im_field_t *fld, im_ray_t r, float ta, float tb, int in,
                              float ga, float delta, float h_min, int max_steps, int iters,
                              float tol, int *cost)
{
    float t = ta, g = ga;
    for (int k = 0; k < max_steps && t < tb; ++k) {
        int bin;
        float t_bin = im_bin_exit(fld, r, t, &bin);
        float t_seg = fmin(fmin(t + delta, tb), fmax(t_bin, t + h_min));
        float lam = im_lipschitz(fld, bin, r, t, t_seg);
        ++*cost;
        float safe = lam > 0.0f ? fabs(g) / lam : INFINITY;
        float step;
        if (safe >= t_seg - t) {
            step = t_seg - t;
            delta *= 2.0f;
        } else {
            step = fmax(safe, h_min);
            delta = fmax(2.0f * safe, h_min);
        }
        float tn = fmin(t + step, tb);
        float gn = im_g(fld, r, tn);
        ++*cost;
        if ((gn > 0.0f) != in)
            return im_illinois(fld, r, t, tn, g, gn, iters, tol, cost);
        t = tn;
        g = gn;
    }
    return -1.0f;
}
