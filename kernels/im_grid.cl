/* Grid preparation: conservative bounds of D over bricks (the front's test), corner densities of
 * the bricks the front kept, and the alive test of each brick. */

/* The nearest (*far2: farthest) squared distance along one axis from IM_LANES coordinates x
 * to the interval [lo, hi]. */
inline im_lanes_t im_lanes_gap2(im_lanes_t x, float lo, float hi, im_lanes_t *far2)
{
    im_lanes_t n = fmax(fmax(lo - x, x - hi), 0.0f);
    im_lanes_t f = fmax(fabs(x - lo), fabs(x - hi));
    *far2 = f * f;
    return n * n;
}

/* q of each vertex of the bin chunk at ch at the nearest point of the box [blo, bhi] (*qf: at
 * the farthest). */
inline im_lanes_t im_chunk_box_q(__global const float *ch, float3 blo, float3 bhi,
                                 im_lanes_t *qf)
{
    im_lanes_t fx, fy, fz;
    im_lanes_t nx = im_lanes_gap2(im_chunk_row(ch, 0), blo.x, bhi.x, &fx);
    im_lanes_t ny = im_lanes_gap2(im_chunk_row(ch, 1), blo.y, bhi.y, &fy);
    im_lanes_t nz = im_lanes_gap2(im_chunk_row(ch, 2), blo.z, bhi.z, &fz);
    im_lanes_t w = im_chunk_row(ch, 3);
    *qf = (fx + fy + fz) * w;
    return (nx + ny + nz) * w;
}

/* Bounds (lo, hi) of D over the box [blo, bhi], a chunk of the bin at a time. Each term is
 * bounded by k at the nearest and the farthest point of the box (k decreases in q); negative
 * strengths swap the roles. */
inline float2 im_box_bounds(const im_field_t *fld, int bin, float3 blo, float3 bhi)
{
    im_lanes_t lo = (im_lanes_t)(0.0f), hi = lo, zero = lo;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t qf, qn = im_chunk_box_q(ch, blo, bhi, &qf);
        im_lanes_t s = im_chunk_row(ch, 4), cut = im_chunk_row(ch, 5);
        im_lanes_t kn = qn < cut ? im_k_lanes(qn, fld->sharpness) : zero;
        im_lanes_t kf = qf < cut ? im_k_lanes(qf, fld->sharpness) : zero;
        im_lanes_int_t pos = s >= 0.0f;
        hi += s * (pos ? kn : kf);
        lo += s * (pos ? kf : kn);
    }
    return (float2)(im_lanes_sum(lo), im_lanes_sum(hi));
}

/* Bounds (lo[c], hi[c]) of D over each cell of the 2x2x2 block of cells of edge `cell` from
 * blo, c the cell's offset bits (x first), in one pass over the bin: a term's nearest and
 * farthest squared distances to a box are sums over the axes, and per axis the block has two
 * halves, so two pairs per axis give all eight cells. A chunk of the bin none of whose terms
 * reaches the block is skipped at once. */
inline void im_block_cell_bounds(const im_field_t *fld, int bin, float3 blo, float cell,
                                 float *lo, float *hi)
{
    im_lanes_t vlo[8], vhi[8], zero = (im_lanes_t)(0.0f);
    for (int c = 0; c < 8; ++c) vlo[c] = vhi[c] = zero;
    float3 mid = blo + cell, bhi = blo + 2.0f * cell;
    int end = fld->bin_start[bin + 1];
    for (int j = fld->bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld->chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t x = im_chunk_row(ch, 0), y = im_chunk_row(ch, 1);
        im_lanes_t z = im_chunk_row(ch, 2);
        im_lanes_t w = im_chunk_row(ch, 3);
        im_lanes_t s = im_chunk_row(ch, 4);
        im_lanes_t cut = im_chunk_row(ch, 5);
        /* per axis, the nearest (n) and farthest (f) squared distances to each half */
        im_lanes_t fx0, fx1, fy0, fy1, fz0, fz1;
        im_lanes_t nx0 = im_lanes_gap2(x, blo.x, mid.x, &fx0);
        im_lanes_t nx1 = im_lanes_gap2(x, mid.x, bhi.x, &fx1);
        im_lanes_t ny0 = im_lanes_gap2(y, blo.y, mid.y, &fy0);
        im_lanes_t ny1 = im_lanes_gap2(y, mid.y, bhi.y, &fy1);
        im_lanes_t nz0 = im_lanes_gap2(z, blo.z, mid.z, &fz0);
        im_lanes_t nz1 = im_lanes_gap2(z, mid.z, bhi.z, &fz1);
        im_lanes_t nb = (fmin(nx0, nx1) + fmin(ny0, ny1) + fmin(nz0, nz1)) * w;
        if (!im_lanes_any(nb < cut))
            continue;
        im_lanes_int_t pos = s >= 0.0f;
        for (int c = 0; c < 8; ++c) {
            im_lanes_t qn = (((c & 1) ? nx1 : nx0) + ((c & 2) ? ny1 : ny0) +
                             ((c & 4) ? nz1 : nz0)) * w;
            im_lanes_t qf = (((c & 1) ? fx1 : fx0) + ((c & 2) ? fy1 : fy0) +
                             ((c & 4) ? fz1 : fz0)) * w;
            im_lanes_t kn = qn < cut ? im_k_lanes(qn, fld->sharpness) : zero;
            im_lanes_t kf = qf < cut ? im_k_lanes(qf, fld->sharpness) : zero;
            vhi[c] += s * (pos ? kn : kf);
            vlo[c] += s * (pos ? kf : kn);
        }
    }
    for (int c = 0; c < 8; ++c) {
        lo[c] = im_lanes_sum(vlo[c]);
        hi[c] = im_lanes_sum(vhi[c]);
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
