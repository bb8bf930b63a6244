/* Grid preparation: conservative bounds of D over bricks (the front's test), corner densities of
 * the bricks the front kept, and the alive test of each brick. */

/* q of vertex v (xyz, w = 1/R^2) at the nearest (*qf: farthest) point of the box [blo, bhi]. */
inline float im_box_q(float4 v, float3 blo, float3 bhi, float *qf)
{
    float3 en = fmax(fmax(blo - v.xyz, v.xyz - bhi), (float3)(0.0f));
    float3 ef = fmax(fabs(v.xyz - blo), fabs(v.xyz - bhi));
    *qf = dot(ef, ef) * v.w;
    return dot(en, en) * v.w;
}

/* Bounds (lo, hi) of D over the box [blo, bhi]. Each term is bounded by k at the nearest and
 * the farthest point of the box (k decreases in q); negative strengths swap the roles. */
inline float2 im_box_bounds(const im_field_t *fld, int bin, float3 blo, float3 bhi)
{
    float lo = 0.0f, hi = 0.0f;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        for (int l = 0; l < IM_LANES; ++l) {
            float2 sq;
            float4 v = im_chunk_vertex(ch, l, &sq);
            float qf, qn = im_box_q(v, blo, bhi, &qf);
            if (qn >= sq.y)
                continue;
            float kn = im_k(qn, fld->sharpness);
            float kf = qf < sq.y ? im_k(qf, fld->sharpness) : 0.0f;
            if (sq.x >= 0.0f) { hi += sq.x * kn; lo += sq.x * kf; }
            else              { hi += sq.x * kf; lo += sq.x * kn; }
        }
    }
    return (float2)(lo, hi);
}

/* Bounds (lo[c], hi[c]) of D over each cell of the 2x2x2 block of cells of edge `cell` from
 * blo, c the cell's offset bits (x first), in one pass over the bin: a term's nearest and
 * farthest squared distances to a box are sums over the axes, and per axis the block has two
 * halves, so two pairs per axis give all eight cells. A term that reaches no point of the
 * block is skipped at once. */
inline void im_block_cell_bounds(const im_field_t *fld, int bin, float3 blo, float cell,
                                 float *lo, float *hi)
{
    for (int c = 0; c < 8; ++c) lo[c] = hi[c] = 0.0f;
    float3 mid = blo + cell, bhi = blo + 2.0f * cell;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        for (int l = 0; l < IM_LANES; ++l) {
            float2 sq;
            float4 v = im_chunk_vertex(ch, l, &sq);
            float3 n0 = fmax(fmax(blo - v.xyz, v.xyz - mid), (float3)(0.0f));
            float3 n1 = fmax(fmax(mid - v.xyz, v.xyz - bhi), (float3)(0.0f));
            float3 f0 = fmax(fabs(v.xyz - blo), fabs(v.xyz - mid));
            float3 f1 = fmax(fabs(v.xyz - mid), fabs(v.xyz - bhi));
            n0 *= n0; n1 *= n1; f0 *= f0; f1 *= f1;
            float3 nb = fmin(n0, n1);
            if ((nb.x + nb.y + nb.z) * v.w >= sq.y)
                continue;
            for (int c = 0; c < 8; ++c) {
                float qn = ((c & 1) ? n1.x : n0.x) + ((c & 2) ? n1.y : n0.y) +
                           ((c & 4) ? n1.z : n0.z);
                float qf = ((c & 1) ? f1.x : f0.x) + ((c & 2) ? f1.y : f0.y) +
                           ((c & 4) ? f1.z : f0.z);
                qn *= v.w;
                qf *= v.w;
                if (qn >= sq.y)
                    continue;
                float kn = im_k(qn, fld->sharpness);
                float kf = qf < sq.y ? im_k(qf, fld->sharpness) : 0.0f;
                if (sq.x >= 0.0f) { hi[c] += sq.x * kn; lo[c] += sq.x * kf; }
                else              { hi[c] += sq.x * kf; lo[c] += sq.x * kn; }
            }
        }
    }
}

/* F = D * N with N in [nlo, nhi]: the front's verdict on one brick.
 * 0: F < T everywhere (closed); 1: F > T everywhere (interior, nothing stored);
 * 2: the surface may cross it. A relative slack of 1e-4 absorbs float32 rounding. */
inline uchar im_classify(float2 d, float nlo, float nhi, float threshold)
{
    float a = d.x * nlo, b = d.x * nhi, c = d.y * nlo, e = d.y * nhi;
    float flo = fmin(fmin(a, b), fmin(c, e)), fhi = fmax(fmax(a, b), fmax(c, e));
    float slack = 1e-4f * threshold + 1e-6f * (fabs(flo) + fabs(fhi));
    if (fhi < threshold - slack) return 0;
    if (flo > threshold + slack) return 1;
    return 2;
}
