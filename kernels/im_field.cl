/* Field terms: the falloff k(q), its derivative, and F(p) / grad F(p) over the vertex bins. */

/* k(q) for q inside the support; callers test the support (q < vsq.y) first. */
inline float im_k(float q, float b)
{
#if IM_FALLOFF == IM_FALLOFF_LINEAR
    return 1.0f - sqrt(q);
#elif IM_FALLOFF == IM_FALLOFF_SOFT
    float w = 1.0f - q;
    return w * w * w;
#elif IM_FALLOFF == IM_FALLOFF_WYVILL
    return 1.0f + q * (-22.0f / 9.0f + q * (17.0f / 9.0f - q * (4.0f / 9.0f)));
#elif IM_FALLOFF == IM_FALLOFF_BLINN
    return exp(-b * q);
#else
    return 1.0f / fmax(q, IM_Q_FLOOR);
#endif
}

/* dk/dq inside the support. linear is singular at q = 0 (a cone tip): the derivative is
 * clamped there, which gives a zero-length gradient that the shader tolerates. */
inline float im_dk(float q, float b)
{
#if IM_FALLOFF == IM_FALLOFF_LINEAR
    return q > 0.0f ? -0.5f * rsqrt(q) : 0.0f;
#elif IM_FALLOFF == IM_FALLOFF_SOFT
    float w = 1.0f - q;
    return -3.0f * w * w;
#elif IM_FALLOFF == IM_FALLOFF_WYVILL
    return -22.0f / 9.0f + q * (34.0f / 9.0f - q * (12.0f / 9.0f));
#elif IM_FALLOFF == IM_FALLOFF_BLINN
    return -b * exp(-b * q);
#else
    return q > IM_Q_FLOOR ? -1.0f / (q * q) : 0.0f;
#endif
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

/* D(p): the sum of the terms of every vertex listed in p's bin. */
inline float im_density(const im_field_t *fld, float3 p)
{
    int bin = im_bin_of(fld, p);
    int end = fld->bin_start[bin + 1];
    float sum = 0.0f;
    for (int i = fld->bin_start[bin]; i < end; ++i) {
        float4 v = fld->vtx[i];
        float2 sq = fld->vsq[i];
        float3 e = p - v.xyz;
        float q = dot(e, e) * v.w;
        if (q < sq.y)
            sum += sq.x * im_k(q, fld->sharpness);
    }
    return sum;
}

/* D(p) and grad D(p). */
inline float im_density_grad(const im_field_t *fld, float3 p, float3 *grad)
{
    int bin = im_bin_of(fld, p);
    int end = fld->bin_start[bin + 1];
    float sum = 0.0f;
    float3 g = (float3)(0.0f);
    for (int i = fld->bin_start[bin]; i < end; ++i) {
        float4 v = fld->vtx[i];
        float2 sq = fld->vsq[i];
        float3 e = p - v.xyz;
        float q = dot(e, e) * v.w;
        if (q < sq.y) {
            sum += sq.x * im_k(q, fld->sharpness);
            g += (sq.x * im_dk(q, fld->sharpness) * 2.0f * v.w) * e;
        }
    }
    *grad = g;
    return sum;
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
