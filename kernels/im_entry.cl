/* All __kernel entry points. The argument lists change with the KernelSpec: a feature the scene
 * does not use has neither code nor arguments here. */
#include "im_config.h"
#include "im_types.h"
#if IM_NOISE
#include "im_noise.cl"
#endif
#include "im_field.cl"
#include "im_dda.cl"
#include "im_trace.cl"
#include "im_grid.cl"
#if IM_SEGMENT_CODE
#include "im_segment.cl"
#endif

#if IM_NOISE
#define IM_NOISE_ARGS                                                                          \
    , __global const float4 *noise_off, const float noise_amp, const float noise_gain,        \
        const int noise_octaves, const float4 noise_lip
#define IM_NOISE_FILL(f)                                                                       \
    (f).noise_off = noise_off; (f).noise_amp = noise_amp; (f).noise_gain = noise_gain;        \
    (f).noise_octaves = noise_octaves; (f).noise_lip = noise_lip;
#else
#define IM_NOISE_ARGS
#define IM_NOISE_FILL(f)
#endif

/* The binned field, first in every kernel's argument list. */
#define IM_FIELD_ARGS                                                                          \
    __global const int *bin_start, __global const float *bin_chunks, const float inv_bin,       \
        const int4 bin_dims, const float threshold, const float sharpness IM_NOISE_ARGS
#define IM_FIELD_FILL(f)                                                                       \
    im_field_t f;                                                                              \
    f.bin_start = bin_start; f.chunks = bin_chunks; f.inv_bin = inv_bin;                      \
    f.bin_dims = bin_dims; f.threshold = threshold; f.sharpness = sharpness;                   \
    IM_NOISE_FILL(f)

/* Camera and image, per FIELD.md section 5, in the local frame. A launch traces either the
 * pixel centres of rows [row0, row0 + global_size(1)) (n_samples = 0), or a list of rays
 * (n_samples > 0, the antialiasing pass, trace.py): work-item k takes the pixel-space position
 * sample_xy[k], where (i + 0.5, j + 0.5) is the centre of pixel (i, j), writes output k, and
 * row0 is unused. */
#define IM_CAMERA_ARGS                                                                         \
    const int width, const int height, const int row0, const float4 cam_o, const float4 cam_f, \
        const float4 cam_r, const float4 cam_u, const float2 tan_xy, const float t_near,       \
        const float t_far, const float4 light, __global const float2 *sample_xy,               \
        const int n_samples

#define IM_OUT_ARGS __global float4 *out_rgba, __global float *out_z IM_OUT_N IM_OUT_P IM_OUT_T IM_OUT_COST
#if IM_WANT_N
#define IM_OUT_N , __global float4 *out_n
#else
#define IM_OUT_N
#endif
#if IM_WANT_P
#define IM_OUT_P , __global float4 *out_p
#else
#define IM_OUT_P
#endif
#if IM_WANT_T
#define IM_OUT_T , __global float *out_t
#else
#define IM_OUT_T
#endif
#if IM_WANT_COST
#define IM_OUT_COST , __global float *out_cost
#else
#define IM_OUT_COST
#endif

/* The ray through pixel-space position s (x from the left, y from the top, in pixels). */
inline im_ray_t im_camera_ray(float2 s, int width, int height, float4 cam_o, float4 cam_f,
                              float4 cam_r, float4 cam_u, float2 tan_xy)
{
    float x = (2.0f * s.x / (float)width - 1.0f) * tan_xy.x;
    float y = (1.0f - 2.0f * s.y / (float)height) * tan_xy.y;
    im_ray_t r;
    r.o = cam_o.xyz;
    r.d = normalize(cam_f.xyz + x * cam_r.xyz + y * cam_u.xyz);
    return r;
}

/* Every render kernel's prologue: the work-item's output index `pix` and its ray `r` (see
 * IM_CAMERA_ARGS); a work-item past the image or the list returns. */
#define IM_PRIMARY_RAY(pix, r)                                                                 \
    size_t pix;                                                                                \
    float2 pos_;                                                                               \
    if (n_samples > 0) {                                                                       \
        pix = get_global_id(0);                                                                \
        if (pix >= (size_t)n_samples) return;                                                  \
        pos_ = sample_xy[pix];                                                                 \
    } else {                                                                                   \
        int i_ = get_global_id(0), j_ = row0 + get_global_id(1);                               \
        if (i_ >= width || j_ >= height) return;                                               \
        pix = (size_t)j_ * width + i_;                                                         \
        pos_ = (float2)((float)i_ + 0.5f, (float)j_ + 0.5f);                                   \
    }                                                                                          \
    im_ray_t r = im_camera_ray(pos_, width, height, cam_o, cam_f, cam_r, cam_u, tan_xy)

/* Writes output `pix`: a hit at t (t < 0: a miss). */
#define IM_WRITE_PIXEL(fld, r, t, cost)                                                        \
    IM_WRITE_PIXEL_N(fld, r, t, cost, im_normal(&(fld), p_, (r).d))
/* ... with the normal at the hit point p_ given by the expression `normal` */
#define IM_WRITE_PIXEL_N(fld, r, t, cost, normal)                                              \
    do {                                                                                       \
        float3 n_ = (float3)(0.0f), p_ = (float3)(0.0f);                                       \
        float4 rgba_ = (float4)(0.0f);                                                         \
        float z_ = z_background;                                                              \
        if ((t) >= 0.0f) {                                                                     \
            p_ = im_at(r, t);                                                                  \
            n_ = (normal);                                                                     \
            rgba_ = im_shade(n_, (r).d, light.xyz);                                            \
            z_ = (t) * dot((r).d, cam_f.xyz);                                                  \
        }                                                                                      \
        out_rgba[pix] = rgba_;                                                                 \
        out_z[pix] = z_;                                                                       \
        IM_STORE_N(n_); IM_STORE_P(p_, t); IM_STORE_T(t); IM_STORE_COST(cost);                 \
    } while (0)
#if IM_WANT_N
#define IM_STORE_N(n) out_n[pix] = (float4)((n), 0.0f)
#else
#define IM_STORE_N(n)
#endif
#if IM_WANT_P
#define IM_STORE_P(p, t) out_p[pix] = (float4)((p), (t) >= 0.0f ? 1.0f : 0.0f)
#else
#define IM_STORE_P(p, t)
#endif
#if IM_WANT_T
#define IM_STORE_T(t) out_t[pix] = (t) >= 0.0f ? (t) : z_background
#else
#define IM_STORE_T(t)
#endif
#if IM_WANT_COST
#define IM_STORE_COST(c) out_cost[pix] = (float)(c)
#else
#define IM_STORE_COST(c)
#endif

/* The front's test on a batch of bricks (both methods use it to bound the surface): out[k] = im_classify of brick bricks[k]. */
__kernel void im_classify_bricks(IM_FIELD_ARGS, __global const int4 *bricks, const int n,
                                 const float brick_size, const int bin_bricks, const float nlo,
                                 const float nhi, __global uchar *out)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    int4 b = bricks[k];
    float3 lo = convert_float3(b.xyz) * brick_size;
    int bin = im_box_bin(&fld, b.xyz, bin_bricks);
    out[k] = im_classify(im_box_bounds(&fld, bin, lo, lo + brick_size), nlo, nhi, threshold);
}

#if IM_METHOD == IM_METHOD_GRID

/* Corner values F - T of each kept brick, (IM_BRICK+1)^3 per brick, x fastest: one work-item per
 * row of IM_BRICK+1 corners along x, over the brick's bin, a chunk of IM_LANES vertices at a
 * time. A vertex's y and z offsets are shared by the row, so one test drops a chunk none of
 * whose supports reaches the row (most of a bin's, for small radii) before any corner is looked
 * at; the row's densities are summed in registers, lane by lane, then the noise factor. */
__kernel void im_eval_corners(IM_FIELD_ARGS, __global const int4 *bricks, const int n,
                              const float cell, const int bin_bricks, __global float *corners)
{
    const int E = IM_BRICK + 1;
    int gid = get_global_id(0);
    if (gid >= n * E * E) return;
    IM_FIELD_FILL(fld);
    int slot = gid / (E * E), row = gid % (E * E);
    int3 b = bricks[slot].xyz;
    int3 base = b * IM_BRICK + (int3)(0, row % E, row / E);
    float3 p0 = convert_float3(base) * cell;
    int bin = im_box_bin(&fld, b, bin_bricks);
    im_lanes_t d[IM_BRICK + 1];
    for (int i = 0; i < E; ++i) d[i] = (im_lanes_t)(0.0f);
    int end = fld.bin_start[bin + 1];
    for (int j = fld.bin_start[bin]; j < end; ++j) {
        __global const float *ch = fld.chunks + (size_t)j * IM_CHUNK_FLOATS;
        im_lanes_t w = im_chunk_row(ch, 3);
        im_lanes_t cut = im_chunk_row(ch, 5);
        im_lanes_t ey = p0.y - im_chunk_row(ch, 1);
        im_lanes_t ez = p0.z - im_chunk_row(ch, 2);
        im_lanes_t qyz = (ey * ey + ez * ez) * w;
        if (!im_lanes_any(qyz < cut)) continue;
        im_lanes_t vx = im_chunk_row(ch, 0), s = im_chunk_row(ch, 4);
        for (int i = 0; i < E; ++i) {
            im_lanes_t ex = convert_float(base.x + i) * cell - vx;
            im_lanes_t q = qyz + ex * ex * w;
            d[i] += q < cut ? s * im_k_lanes(q, fld.sharpness) : (im_lanes_t)(0.0f);
        }
    }
    __global float *out = corners + (size_t)slot * IM_BRICK_CORNERS + row * E;
    for (int i = 0; i < E; ++i) {
        float f = im_lanes_sum(d[i]);
#if IM_NOISE
        if (f != 0.0f)
            f *= 1.0f + fld.noise_amp * im_fbm(&fld, (float3)(convert_float(base.x + i) * cell,
                                                              p0.y, p0.z));
#endif
        out[i] = f - threshold;
    }
}

/* Per kept brick k: alive[k] = 1 when its corners are not all of one sign, else the side of T
 * they are all on (0: outside, 2: inside). masks holds IM_MASK_STRIDE words per brick: one bit
 * per cell, first "alive" (the cell's 8 corners differ in sign), then "inside" (its first corner
 * is > 0: for a cell that is not alive, the side of T of all of it), then, in the no-miss mode,
 * "maybe", and the blocks' interpolation error bounds (both set by im_maybe_cells). */
__kernel void im_alive_bricks(__global const float *corners, const int n, __global uchar *alive,
                              __global uint *masks)
{
    int k = get_global_id(0);
    if (k >= n) return;
    __global const float *c = corners + (size_t)k * IM_BRICK_CORNERS;
    __global uint *m = masks + (size_t)k * IM_MASK_STRIDE;
    const int E = IM_BRICK + 1;
    uint any = 0, all_in = ~0u;
    for (int w = 0; w < IM_MASK_WORDS; ++w) {
        uint bits = 0, signs = 0;
        for (int b = 0; b < 32; ++b) {
            int cell = w * 32 + b;
            if (cell >= IM_BRICK * IM_BRICK * IM_BRICK) break;
            int x = cell % IM_BRICK, y = (cell / IM_BRICK) % IM_BRICK, z = cell / (IM_BRICK * IM_BRICK);
            int base = (z * E + y) * E + x;
            int pos = 0, neg = 0;
            for (int q = 0; q < 8; ++q) {
                float v = c[base + (q & 1) + ((q >> 1) & 1) * E + ((q >> 2) & 1) * E * E];
                if (v > 0.0f) pos = 1; else neg = 1;
            }
            if (pos & neg) bits |= 1u << b;
            if (c[base] > 0.0f) signs |= 1u << b; else all_in = 0u;
        }
        m[w] = bits;
        m[IM_MASK_WORDS + w] = signs;
#if IM_NO_MISS
        m[2 * IM_MASK_WORDS + w] = 0u; /* im_maybe_cells sets these */
#endif
        any |= bits;
    }
#if IM_NO_MISS
    for (int b = 0; b < 2 * IM_BLOCKS; ++b)
        m[IM_MASK_SETS * IM_MASK_WORDS + b] = as_uint(INFINITY);
#endif
    alive[k] = any != 0 ? 1 : (all_in ? 2 : 0);
}

/* A crossing at th, the ray having been on side `before` until then: moved to the true field's
 * root, or -1 when that search finds the crossing spurious. */
inline float im_grid_hit(const im_field_t *fld, im_ray_t r, float th, int before, float cell,
                         float t_min, int refine_iters, float4 *gn, int *cost)
{
    if (refine_iters == 0)
        return th;
    return im_refine_true(fld, r, th, before, IM_SEARCH_STEP * cell, t_min, refine_iters,
                          IM_REFINE_TOL * cell, gn, cost);
}

/* The ray enters, at t, a brick or cell wholly on `side` of T: a side other than the one it
 * carries (*in, -1: not known yet) is a crossing on the shared face, refined on F (the hit, or
 * -1); the ray then carries `side`. */
inline float im_enter_side(const im_field_t *fld, im_ray_t r, float t, int side, int *in,
                           float cell, float t_min, int refine_iters, float4 *gn, int *cost)
{
    float hit = -1.0f;
    if (*in >= 0 && side != *in)
        hit = im_grid_hit(fld, r, t, *in, cell, t_min, refine_iters, gn, cost);
    *in = side;
    return hit;
}

#if IM_NO_MISS
#if IM_FALLOFF != IM_FALLOFF_LINEAR
/* How far F can be from the trilinear interpolant of a cell's corners over the cell of edge h,
 * given lo <= d2F/dx_a^2 <= hi there along each axis (curv, from im_box_curvature): along one
 * axis linear interpolation's error is F - I = -F''(xi) (x - a)(b - x) / 2, once per axis, so x:
 * how far F can rise above the interpolant, (3 h^2 / 8) max(-lo, 0); y: how far it can drop
 * below it, (3 h^2 / 8) max(hi, 0). INFINITY where a bound is not finite (or NaN). */
inline float2 im_interpolation_error(float h, float2 curv)
{
    float s = 0.375f * h * h * 1.001f;
    float rise = curv.x < 0.0f ? -s * curv.x : (curv.x >= 0.0f ? 0.0f : INFINITY);
    float drop = curv.y > 0.0f ? s * curv.y : (curv.y <= 0.0f ? 0.0f : INFINITY);
    return (float2)(rise, drop);
}

/* The float32 rounding of a cell's corners (g = F - T) and of their interpolant: 1e-4 T and
 * 2e-5 of the corners' F. */
inline float im_corner_slack(const float c[8], float threshold)
{
    float fmax_abs = 0.0f;
    for (int q = 0; q < 8; ++q)
        fmax_abs = fmax(fmax_abs, fabs(c[q] + threshold));
    return 1e-4f * threshold + 2e-5f * fmax_abs;
}

/* The 8 corner values (x fastest) of the cell whose first corner is at base of a brick's
 * corners. */
inline void im_cell_corners(__global const float *bc, int base, float c[8])
{
    const int E = IM_BRICK + 1;
    for (int q = 0; q < 8; ++q)
        c[q] = bc[base + (q & 1) + ((q >> 1) & 1) * E + ((q >> 2) & 1) * E * E];
}

/* Whether F - T keeps the sign of the cell's corners (c, all of one sign) over the whole cell,
 * F rising at most err.x above their interpolant and dropping at most err.y below it there
 * (im_interpolation_error): the interpolant is a convex combination of the corners, so it is at
 * least min |c| from T. Near a smooth surface this clears the cells the first-order bounds
 * cannot (their D interval alone straddles T within a cell or two of it). */
inline int im_cell_keeps_sign(const float c[8], float2 err, float threshold)
{
    float gmin = INFINITY;
    for (int q = 0; q < 8; ++q)
        gmin = fmin(gmin, fabs(c[q]));
    float e = c[0] > 0.0f ? err.y : err.x;
    return e + im_corner_slack(c, threshold) < gmin;
}
#endif

/* The no-miss mode's test, one work-item per 2x2x2 block of cells of the kept bricks: a cell
 * that is not alive but whose conservative bound on F admits a crossing (im_classify == 2)
 * gets its "maybe" bit. The block's own bound is tried first: where it already rules a
 * crossing out, so do its cells' (each cell's box lies in the block's), and none is tested.
 * Then the block's interpolation error bound (from its curvature bound; stored after the masks
 * for the render) clears, by the second-order test of im_cell_keeps_sign, the cells next to a
 * smooth surface, and one more pass over the bin bounds the eight cells (im_block_cell_bounds)
 * for what is left. */
__kernel void im_maybe_cells(IM_FIELD_ARGS, __global const int4 *bricks, const int n,
                             const float cell, const int bin_bricks, const float nlo,
                             const float nhi, __global const float *corners,
                             __global uint *masks)
{
    int gid = get_global_id(0);
    const int H = IM_BRICK / 2, blocks = H * H * H;
    if (gid >= n * blocks) return;
    IM_FIELD_FILL(fld);
    int k = gid / blocks, bi = gid % blocks;
    __global uint *m = masks + (size_t)k * IM_MASK_STRIDE;
    int3 bl = 2 * (int3)(bi % H, (bi / H) % H, bi / (H * H));
    int todo = 0; /* bit q: cell q of the block is not alive (alive: the interpolant has it) */
    for (int q = 0; q < 8; ++q) {
        int3 lc = bl + (int3)(q & 1, (q >> 1) & 1, (q >> 2) & 1);
        int li = (lc.z * IM_BRICK + lc.y) * IM_BRICK + lc.x;
        if (!((m[li >> 5] >> (li & 31)) & 1u))
            todo |= 1 << q;
    }
    /* a block of alive cells only still gets its error bound, for the render */
    int4 b = bricks[k];
    int bin = im_box_bin(&fld, b.xyz, bin_bricks);
    float3 blo = convert_float3(b.xyz * IM_BRICK + bl) * cell;
    if (im_classify(im_box_bounds(&fld, bin, blo, blo + 2.0f * cell), nlo, nhi, threshold) != 2)
        return;
#if IM_FALLOFF != IM_FALLOFF_LINEAR
    float2 err = im_interpolation_error(
        cell, im_box_curvature(&fld, bin, blo, blo + 2.0f * cell, nlo, nhi));
    /* for the render's cells: how far F may rise above the interpolant, then fall below it */
    m[IM_MASK_SETS * IM_MASK_WORDS + 2 * bi] = as_uint(err.x);
    m[IM_MASK_SETS * IM_MASK_WORDS + 2 * bi + 1] = as_uint(err.y);
    if (err.x < INFINITY || err.y < INFINITY) {
        __global const float *bc = corners + (size_t)k * IM_BRICK_CORNERS;
        const int E = IM_BRICK + 1;
        for (int q = 0; q < 8; ++q) {
            int3 lc = bl + (int3)(q & 1, (q >> 1) & 1, (q >> 2) & 1);
            float c[8];
            if (!((todo >> q) & 1)) continue;
            im_cell_corners(bc, (lc.z * E + lc.y) * E + lc.x, c);
            if (im_cell_keeps_sign(c, err, threshold))
                todo &= ~(1 << q);
        }
    }
#endif
    if (todo == 0) return;
    float lo[8], hi[8];
    im_block_cell_bounds(&fld, bin, blo, cell, lo, hi);
    for (int q = 0; q < 8; ++q) {
        if (!((todo >> q) & 1) || im_classify((float2)(lo[q], hi[q]), nlo, nhi, threshold) != 2)
            continue;
        int3 lc = bl + (int3)(q & 1, (q >> 1) & 1, (q >> 2) & 1);
        int li = (lc.z * IM_BRICK + lc.y) * IM_BRICK + lc.x;
        atomic_or(&m[2 * IM_MASK_WORDS + (li >> 5)], 1u << (li & 31));
    }
}

/* The no-miss mode in a cell its bound cannot rule out: the first crossing of F on [ta, tb] by
 * segment tracing, or -1 with *in F's side where the trace stopped, at or past tb (up to t_max).
 * A trace that already reached into the cell (*s at or past ta) goes on from its state;
 * otherwise F is evaluated at ta, and a side other than the one the ray carries (*in, -1: not
 * known yet) is a crossing on the entry face, refined around it. */
inline float im_grid_trace(const im_field_t *fld, im_ray_t r, float ta, float tb, float t_max,
                           int *in, im_seg_state_t *s, float cell, float t_min,
                           int refine_iters, float4 *gn, int *cost)
{
    if (!(s->t >= ta)) {
        float3 grad;
        s->t = ta;
        s->g = im_g_slope(fld, r, ta, &grad, &s->slope);
        s->delta = tb - ta;
        ++*cost;
        int side = s->g > 0.0f;
        if (*in >= 0 && side != *in) {
            float t = im_grid_hit(fld, r, ta, *in, cell, t_min, max(refine_iters, 1), gn, cost);
            if (t >= 0.0f) return t;
        }
        *in = side;
    }
    return im_segment_trace(fld, r, s, tb, t_max, *in, IM_NO_MISS_STEP * cell,
                            IM_NO_MISS_MAX_STEPS, refine_iters + 8, IM_REFINE_TOL * cell, gn,
                            cost);
}
#endif

/* max - min of a cell's 8 corner values */
inline float im_range8(const float c[8])
{
    float lo = c[0], hi = c[0];
    for (int q = 1; q < 8; ++q) { lo = fmin(lo, c[q]); hi = fmax(hi, c[q]); }
    return hi - lo;
}

/* A grazing ray's closest approach at tp: a crossing when the true F, there or at its own
 * closest approach nearby, is on the other side of T and the search around that point brackets
 * F's root, else -1 (`before` follows the interpolant, which may be on the wrong side after a
 * spurious crossing: then F brackets nothing). F's extremum along the ray differs from the
 * interpolant's by up to the interpolation error over F'' (a good part of a cell on a smooth
 * silhouette), so from F's slope at tp and a cell/16 further uphill, a secant of the slope finds
 * where it vanishes, within a cell of tp. Two gradient evaluations and one of F when F stays on
 * the ray's side. */
inline float im_grid_graze(const im_field_t *fld, im_ray_t r, float tp, int before, float cell,
                           float t_min, int refine_iters, float4 *gn, int *cost)
{
    float3 grad;
    float s0, s1;
    float g0 = im_g_slope(fld, r, tp, &grad, &s0);
    ++*cost;
    float tx = tp;
    if ((g0 > 0.0f) == before) {
        /* towards T: uphill from outside (before = 0), downhill from inside */
        float dir = (s0 > 0.0f) != before ? 1.0f : -1.0f;
        float t1 = fmax(tp + dir * 0.0625f * cell, t_min);
        float g1 = im_g_slope(fld, r, t1, &grad, &s1);
        ++*cost;
        if ((g1 > 0.0f) != before) {
            tx = t1;
        } else {
            float te = tp - s0 * (t1 - tp) / (s1 - s0);
            if (!(fabs(te - tp) <= cell) || te < t_min)
                return -1.0f; /* also a slope that does not turn (NaN) */
            ++*cost;
            if ((im_g(fld, r, te) > 0.0f) == before)
                return -1.0f;
            tx = te;
        }
    }
    return im_refine_true(fld, r, tx, before, IM_SEARCH_STEP * cell, t_min,
                          max(refine_iters, 1), IM_REFINE_TOL * cell, gn, cost);
}

/* One stored brick of the grid walk: the ray over [bd->t, tb_out] through the brick's cells
 * (corners bc, cell masks bm), carrying the side it is on (*in) and, in the no-miss mode, its
 * segment trace of F (*seg). In an alive cell the interpolant's exact first root is found. The
 * hit, or -1. */
inline float im_grid_brick(const im_field_t *fld, im_ray_t r, const im_dda_t *bd, float tb_out,
                           __global const float *bc, __global const uint *bm, float cell,
                           float t0, int bisect_iters, int refine_iters, int *in,
                           im_seg_state_t *seg, float4 *gn, int *cost)
{
    const float inv_cell = 1.0f / cell;
    float hit = -1.0f;
    int3 clo = bd->cell * IM_BRICK, chi = clo + (IM_BRICK - 1);
    im_dda_t cd;
    im_dda_init(&cd, r, bd->t, cell, clo, chi);
    for (int cguard = 3 * IM_BRICK + 3; cguard > 0; --cguard) {
        int last = im_dda_exit(&cd) >= tb_out || im_dda_last(&cd, clo, chi);
        float tc_out = last ? tb_out : im_dda_exit(&cd);
        if (tc_out > cd.t) {
            int3 l = cd.cell - clo;
            int li = (l.z * IM_BRICK + l.y) * IM_BRICK + l.x;
            uint bit = 1u << (li & 31);
#if IM_NO_MISS
            int maybe = ((bm[li >> 5] | bm[2 * IM_MASK_WORDS + (li >> 5)]) & bit) != 0;
            if (seg->t >= tc_out) {
                /* a trace of F went past the whole cell: no crossing in it */
            } else if (!maybe) {
                /* F is on one side of T all over the cell (its bound says so) */
                int side = (bm[IM_MASK_WORDS + (li >> 5)] & bit) != 0;
                hit = im_enter_side(fld, r, cd.t, side, in, cell, t0,
                                    refine_iters, gn, cost);
                if (hit >= 0.0f) break;
            } else {
                /* alive or maybe: F itself, with Lipschitz-safe steps; the ray's
                 * side is F's own, proven at every cell it passed */
                float ta = cd.t;
#if IM_FALLOFF != IM_FALLOFF_LINEAR
                const int H = IM_BRICK / 2;
                /* outside (in = 0) F may rise above the interpolant, inside fall below */
                float err = *in < 0 ? INFINITY
                          : as_float(bm[IM_MASK_SETS * IM_MASK_WORDS +
                                        2 * (((l.z / 2) * H + l.y / 2) * H + l.x / 2) + *in]);
                if (err < INFINITY) {
                    /* F is within err (and the corners' rounding) of the interpolant:
                     * until the interpolant comes that close to T, F stays on the
                     * ray's side; a ray that never does skips the cell */
                    const int E = IM_BRICK + 1;
                    float c[8];
                    im_cell_corners(bc, (l.z * E + l.y) * E + l.x, c);
                    float e = err + im_corner_slack(c, fld->threshold);
                    float3 clow = convert_float3(cd.cell) * cell;
                    float3 ua = clamp((im_at(r, cd.t) - clow) * inv_cell, 0.0f, 1.0f);
                    float3 ub = clamp((im_at(r, tc_out) - clow) * inv_cell, 0.0f, 1.0f);
                    float4 k = im_cell_cubic(c, ua, ub);
                    k.x += *in ? -e : e;
                    float after, near, gap;
                    float x = im_cubic_first_root(k, *in, 0.0f, bisect_iters, &after, &near,
                                                  &gap);
                    /* the root is bracketed to 2^-bisect_iters of the segment */
                    ta = x < 0.0f ? INFINITY
                                  : mix(cd.t, tc_out, fmax(x - ldexp(1.0f, -bisect_iters), 0.0f));
                }
#endif
                if (ta < tc_out) {
                    hit = im_grid_trace(fld, r, ta, tc_out, tb_out, in, seg,
                                        cell, t0, refine_iters, gn, cost);
                    if (hit >= 0.0f) break;
                }
            }
#else
            if (bm[li >> 5] & bit) {
                const int E = IM_BRICK + 1;
                int base = (l.z * E + l.y) * E + l.x;
                float c[8] = {bc[base], bc[base + 1], bc[base + E], bc[base + E + 1],
                              bc[base + E * E], bc[base + E * E + 1],
                              bc[base + E * E + E], bc[base + E * E + E + 1]};
                float3 clow = convert_float3(cd.cell) * cell;
                float3 ua = clamp((im_at(r, cd.t) - clow) * inv_cell, 0.0f, 1.0f);
                float3 ub = clamp((im_at(r, tc_out) - clow) * inv_cell, 0.0f, 1.0f);
                float4 k = im_cell_cubic(c, ua, ub);
                ++*cost;
                if (*in < 0) *in = k.x > 0.0f;
                /* at most three roots and a crossing on the entry face */
                float x0 = 0.0f;
                for (int root = 0; root < 4; ++root) {
                    float after, near, gap;
                    float x = im_cubic_first_root(k, *in, x0, bisect_iters, &after,
                                                  &near, &gap);
                    if (x < 0.0f) {
                        /* the ray grazes the interpolant's surface: F, which
                         * differs from it by the interpolation error, may cross */
                        if (near >= 0.0f && gap < IM_GRAZE * im_range8(c))
                            hit = im_grid_graze(fld, r, mix(cd.t, tc_out, near), *in,
                                                cell, t0, refine_iters, gn, cost);
                        break;
                    }
                    hit = im_grid_hit(fld, r, mix(cd.t, tc_out, x), *in, cell, t0,
                                      refine_iters, gn, cost);
                    if (hit >= 0.0f) break;
                    /* spurious: the ray goes on, now on the interpolant's other side */
                    *in = !*in;
                    x0 = after;
                }
                if (hit >= 0.0f) break;
                *in = im_cubic_at(k, 1.0f) > 0.0f;
            } else {
                int side = (bm[IM_MASK_WORDS + (li >> 5)] & bit) != 0;
                hit = im_enter_side(fld, r, cd.t, side, in, cell, t0,
                                    refine_iters, gn, cost);
                if (hit >= 0.0f) break;
            }
#endif
        }
        if (last) break;
        im_dda_step(&cd, clo, chi);
    }
    return hit;
}

/* The grid method, one work-item per pixel of rows [row0, row0 + global_size(1)).
 *
 * The ray carries one sign sequence of F - T through the whole lattice: `in` (-1 until known,
 * 0 outside, 1 inside) is its side after the last cell or brick it crossed, whatever that was:
 * an empty brick (its table entry tells the side), a cell without a crossing (its sign bit),
 * or an alive cell (the sign of its interpolant at the cell's exit). A change of side between
 * two of them (the interpolants of neighbouring cells differ by rounding on their shared face)
 * is a crossing on the face; inside an alive cell the interpolant's exact first root is found.
 * Cells split each brick's [t_in, t_out] with no gap: the last cell ends where the brick does. */
__kernel void im_render_grid(IM_FIELD_ARGS, IM_CAMERA_ARGS, const float cell, const int4 bdims,
                             __global const int *brick_table, const int4 odims,
                             __global const uchar *coarse, __global const float *corners,
                             __global const uint *masks, const int bisect_iters,
                             const int refine_iters, const float z_background, IM_OUT_ARGS)
{
    IM_PRIMARY_RAY(pix, r);
    IM_FIELD_FILL(fld);
    const float bsize = cell * IM_BRICK;
    float t0 = t_near, t1 = t_far, hit = -1.0f;
    int cost = 0;
    float4 gn = (float4)(0.0f); /* grad F at the hit, when its refinement had it (w = 1) */
    if (im_clip_box(r, (float3)(0.0f), convert_float3(bdims.xyz) * bsize, &t0, &t1)) {
        im_dda_t od, bd;
        int3 olo = (int3)(0), ohi = odims.xyz - 1;
        im_dda_init(&od, r, t0, bsize * IM_COARSE, olo, ohi);
        int in = -1;
        im_seg_state_t seg; /* the no-miss mode's segment trace of the last traced cell */
        seg.t = -INFINITY;
        for (int oguard = odims.x + odims.y + odims.z + 3; oguard > 0; --oguard) {
            float to_out = fmin(im_dda_exit(&od), t1);
            uchar occ = coarse[(od.cell.z * odims.y + od.cell.y) * odims.x + od.cell.x];
            if (to_out > od.t && occ < 2) {
                /* a coarse cell of bricks all on one side (0: outside, 1: inside) */
                hit = im_enter_side(&fld, r, od.t, occ == 1, &in, cell, t0, refine_iters, &gn,
                                    &cost);
            } else if (to_out > od.t) {
                /* its bricks, the last one ending where the coarse cell does */
                int3 blo = od.cell * IM_COARSE, bhi = min(blo + IM_COARSE, bdims.xyz) - 1;
                im_dda_init(&bd, r, od.t, bsize, blo, bhi);
                for (int guard = 3 * IM_COARSE + 3; guard > 0; --guard) {
                    int blast = im_dda_exit(&bd) >= to_out || im_dda_last(&bd, blo, bhi);
                    float tb_out = blast ? to_out : im_dda_exit(&bd);
                    int slot = brick_table[(bd.cell.z * bdims.y + bd.cell.y) * bdims.x +
                                           bd.cell.x];
                    if (tb_out > bd.t && slot < 0) {
                        /* a brick without a stored corner is all on one side */
                        hit = im_enter_side(&fld, r, bd.t, slot == IM_SLOT_INSIDE, &in, cell,
                                            t0, refine_iters, &gn, &cost);
                    } else if (tb_out > bd.t) {
                        hit = im_grid_brick(&fld, r, &bd, tb_out,
                                            corners + (size_t)slot * IM_BRICK_CORNERS,
                                            masks + (size_t)slot * IM_MASK_STRIDE,
                                            cell, t0, bisect_iters, refine_iters, &in, &seg,
                                            &gn, &cost);
                    }
                    if (hit >= 0.0f || blast) break;
                    im_dda_step(&bd, blo, bhi);
                }
            }
            if (hit >= 0.0f || to_out >= t1 || !im_dda_step(&od, olo, ohi)) break;
        }
    }
    IM_WRITE_PIXEL_N(fld, r, hit, cost,
                     gn.w > 0.0f ? im_normal_of(gn.xyz, r.d) : im_normal(&fld, p_, r.d));
}

#elif IM_METHOD == IM_METHOD_MARCH

/* Plain ray marching of F with a fixed step over the grid box, then bisection: the baseline. */
__kernel void im_render_march(IM_FIELD_ARGS, IM_CAMERA_ARGS, const float4 box_hi,
                              const float step, const int bisect_iters, const float z_background,
                              IM_OUT_ARGS)
{
    IM_PRIMARY_RAY(pix, r);
    IM_FIELD_FILL(fld);
    float t0 = t_near, t1 = t_far, hit = -1.0f;
    int cost = 0;
    if (im_clip_box(r, (float3)(0.0f), box_hi.xyz, &t0, &t1)) {
        float ta = t0, ga = im_g(&fld, r, t0);
        ++cost;
        int n = max((int)ceil((t1 - t0) / step), 1);
        for (int k = 1; k <= n; ++k) {
            float tb = k == n ? t1 : t0 + step * (float)k;
            float gb = im_g(&fld, r, tb);
            ++cost;
            if ((ga > 0.0f) != (gb > 0.0f)) {
                hit = im_bisect_field(&fld, r, ta, tb, ga, bisect_iters, &cost);
                break;
            }
            ta = tb;
            ga = gb;
        }
    }
    IM_WRITE_PIXEL(fld, r, hit, cost);
}

#elif IM_METHOD == IM_METHOD_SEGMENT

/* Segment tracing of F over the box: no crossing wider than h_min is missed. */
__kernel void im_render_segment(IM_FIELD_ARGS, IM_CAMERA_ARGS, const float4 box_hi,
                                const float h_min, const int max_steps, const int iters,
                                const float z_background, IM_OUT_ARGS)
{
    IM_PRIMARY_RAY(pix, r);
    IM_FIELD_FILL(fld);
    float t0 = t_near, t1 = t_far, hit = -1.0f;
    int cost = 0;
    float4 gn = (float4)(0.0f); /* grad F at the hit, from its polish (w = 1) */
    if (im_clip_box(r, (float3)(0.0f), box_hi.xyz, &t0, &t1)) {
        float3 grad;
        im_seg_state_t s;
        s.t = t0;
        s.g = im_g_slope(&fld, r, t0, &grad, &s.slope);
        s.delta = 0.0625f * fmax(box_hi.x, fmax(box_hi.y, box_hi.z));
        ++cost;
        hit = im_segment_trace(&fld, r, &s, t1, t1, s.g > 0.0f, h_min, max_steps, iters,
                               1e-3f * h_min, &gn, &cost);
    }
    IM_WRITE_PIXEL_N(fld, r, hit, cost,
                     gn.w > 0.0f ? im_normal_of(gn.xyz, r.d) : im_normal(&fld, p_, r.d));
}

#endif
