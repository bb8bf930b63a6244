/* Field terms: the falloff k(q), its derivative, and F(p) / grad F(p) over the vertex bins. */

/* k(q) and dk/dq inside the support, as expressions of q (a float or an im_lanes_t) and b;
 * callers test the support (q < q_cut) first. linear is singular at q = 0 (a cone tip): its
 * derivative is clamped there, which gives a zero-length gradient that the shader tolerates. */
#if IM_FALLOFF == IM_FALLOFF_LINEAR
#define IM_K_OF(q, b) (1.0f - sqrt(q))
#define IM_DK_OF(q, b) ((q) > 0.0f ? -0.5f * rsqrt(q) : 0.0f)
#elif IM_FALLOFF == IM_FALLOFF_SOFT
#define IM_K_OF(q, b) ((1.0f - (q)) * (1.0f - (q)) * (1.0f - (q)))
#define IM_DK_OF(q, b) (-3.0f * (1.0f - (q)) * (1.0f - (q)))
#elif IM_FALLOFF == IM_FALLOFF_WYVILL
#define IM_K_OF(q, b) (1.0f + (q) * (-22.0f / 9.0f + (q) * (17.0f / 9.0f - (q) * (4.0f / 9.0f))))
#define IM_DK_OF(q, b) (-22.0f / 9.0f + (q) * (34.0f / 9.0f - (q) * (12.0f / 9.0f)))
#elif IM_FALLOFF == IM_FALLOFF_BLINN
#define IM_K_OF(q, b) exp(-(b) * (q))
#define IM_DK_OF(q, b) (-(b) * exp(-(b) * (q)))
#else
#define IM_K_OF(q, b) (1.0f / fmax(q, IM_Q_FLOOR))
#define IM_DK_OF(q, b) ((q) > IM_Q_FLOOR ? -1.0f / ((q) * (q)) : 0.0f)
#endif

inline float im_k(float q, float b) { return IM_K_OF(q, b); }
inline float im_dk(float q, float b) { return IM_DK_OF(q, b); }
inline im_lanes_t im_k_lanes(im_lanes_t q, float b) { return IM_K_OF(q, b); }
inline im_lanes_t im_dk_lanes(im_lanes_t q, float b) { return IM_DK_OF(q, b); }

/* Whether any lane of a comparison's result is true (its sign bit set). */
inline int im_lanes_any(im_lanes_int_t m)
{
#if IM_LANES == 16
    int8 h = m.lo | m.hi;
    int4 g = h.lo | h.hi;
#elif IM_LANES == 8
    int4 g = m.lo | m.hi;
#else
    int4 g = m;
#endif
    int2 f = g.lo | g.hi;
    return (f.x | f.y) < 0;
}

/* The sum of an im_lanes_t's lanes, pairwise. */
inline float im_lanes_sum(im_lanes_t v)
{
#if IM_LANES == 16
    float8 h = v.lo + v.hi;
    float4 g = h.lo + h.hi;
#elif IM_LANES == 8
    float4 g = v.lo + v.hi;
#else
    float4 g = v;
#endif
    float2 f = g.lo + g.hi;
    return f.x + f.y;
}

inline int im_bin_of(const im_field_t *fld, float3 p)
{
    int3 c = convert_int3_rtn(p * fld->inv_bin);
    c = clamp(c, (int3)(0), fld->bin_dims.xyz - 1);
    return (c.z * fld->bin_dims.y + c.y) * fld->bin_dims.x + c.x;
}

/* The bin holding box `box` of a lattice whose bins are `per_bin` boxes a side: it lists every
 * vertex whose support reaches the box, faces included. */
inline int im_box_bin(const im_field_t *fld, int3 box, int per_bin)
{
    int3 c = box / per_bin;
    return (c.z * fld->bin_dims.y + c.y) * fld->bin_dims.x + c.x;
}

/* D(p): the sum of the terms of every vertex listed in p's bin, a chunk of IM_LANES terms at
 * a time (the lanes summed at the end). */
inline float im_density(const im_field_t *fld, float3 p)
{
    int bin = im_bin_of(fld, p);
    int end = fld->bin_start[bin + 1];
    im_lanes_t sum = (im_lanes_t)(0.0f);
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *c = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t ex = p.x - im_chunk_row(c, 0), ey = p.y - im_chunk_row(c, 1);
        im_lanes_t ez = p.z - im_chunk_row(c, 2);
        im_lanes_t q = (ex * ex + ey * ey + ez * ez) * im_chunk_row(c, 3);
        im_lanes_t term = im_chunk_row(c, 4) * im_k_lanes(q, fld->sharpness);
        sum += q < im_chunk_row(c, 5) ? term : (im_lanes_t)(0.0f);
    }
    return im_lanes_sum(sum);
}

/* D(p) and grad D(p). */
inline float im_density_grad(const im_field_t *fld, float3 p, float3 *grad)
{
    int bin = im_bin_of(fld, p);
    int end = fld->bin_start[bin + 1];
    im_lanes_t sum = (im_lanes_t)(0.0f), gx = sum, gy = sum, gz = sum;
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *c = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t ex = p.x - im_chunk_row(c, 0), ey = p.y - im_chunk_row(c, 1);
        im_lanes_t ez = p.z - im_chunk_row(c, 2);
        im_lanes_t w = im_chunk_row(c, 3);
        im_lanes_t s = im_chunk_row(c, 4);
        im_lanes_t q = (ex * ex + ey * ey + ez * ez) * w;
        im_lanes_int_t in = q < im_chunk_row(c, 5);
        im_lanes_t zero = (im_lanes_t)(0.0f);
        sum += in ? s * im_k_lanes(q, fld->sharpness) : zero;
        im_lanes_t dg = in ? s * im_dk_lanes(q, fld->sharpness) * 2.0f * w : zero;
        gx += dg * ex;
        gy += dg * ey;
        gz += dg * ez;
    }
    *grad = (float3)(im_lanes_sum(gx), im_lanes_sum(gy), im_lanes_sum(gz));
    return im_lanes_sum(sum);
}

/* F(p) = D(p) (1 + a fbm(p)); without noise F = D. */
inline float im_field(const im_field_t *fld, float3 p)
{
    float d = im_density(fld, p);
#if IM_NOISE
    if (d != 0.0f)
        d *= 1.0f + fld->noise_amp * im_fbm(fld, p);
#endif
    return d;
}

/* F(p) and grad F(p). */
inline float im_field_grad(const im_field_t *fld, float3 p, float3 *grad)
{
    float3 gd;
    float d = im_density_grad(fld, p, &gd);
#if IM_NOISE
    float3 gn;
    float n = im_fbm_grad(fld, p, &gn);
    float fac = 1.0f + fld->noise_amp * n;
    *grad = gd * fac + (d * fld->noise_amp) * gn;
    return d * fac;
#else
    *grad = gd;
    return d;
#endif
}
