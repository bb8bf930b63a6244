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

#if IM_NOISE
#define IM_NOISE_ARGS                                                                          \
    , __global const float4 *noise_off, const float noise_amp, const float noise_gain,        \
        const int noise_octaves
#define IM_NOISE_FILL(f)                                                                       \
    (f).noise_off = noise_off; (f).noise_amp = noise_amp; (f).noise_gain = noise_gain;        \
    (f).noise_octaves = noise_octaves;
#else
#define IM_NOISE_ARGS
#define IM_NOISE_FILL(f)
#endif

/* The binned field, first in every kernel's argument list. */
#define IM_FIELD_ARGS                                                                          \
    __global const int *bin_start, __global const float4 *bin_vtx, __global const float2 *bin_vsq, \
        const float inv_bin, const int4 bin_dims, const float threshold, const float sharpness  \
        IM_NOISE_ARGS
#define IM_FIELD_FILL(f)                                                                       \
    im_field_t f;                                                                              \
    f.bin_start = bin_start; f.vtx = bin_vtx; f.vsq = bin_vsq; f.inv_bin = inv_bin;            \
    f.bin_dims = bin_dims; f.threshold = threshold; f.sharpness = sharpness;                   \
    IM_NOISE_FILL(f)

/* Camera and image, per FIELD.md section 5, in the local frame. */
#define IM_CAMERA_ARGS                                                                         \
    const int width, const int height, const int row0, const float4 cam_o, const float4 cam_f, \
        const float4 cam_r, const float4 cam_u, const float2 tan_xy, const float t_near,       \
        const float t_far, const float4 light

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

inline im_ray_t im_camera_ray(int i, int j, int width, int height, float4 cam_o, float4 cam_f,
                              float4 cam_r, float4 cam_u, float2 tan_xy)
{
    float x = (2.0f * ((float)i + 0.5f) / (float)width - 1.0f) * tan_xy.x;
    float y = (1.0f - 2.0f * ((float)j + 0.5f) / (float)height) * tan_xy.y;
    im_ray_t r;
    r.o = cam_o.xyz;
    r.d = normalize(cam_f.xyz + x * cam_r.xyz + y * cam_u.xyz);
    return r;
}

/* Writes one pixel: a hit at t (t < 0: a miss). */
#define IM_WRITE_PIXEL(fld, r, t, cost)                                                        \
    do {                                                                                       \
        float3 n_ = (float3)(0.0f), p_ = (float3)(0.0f);                                       \
        float4 rgba_ = (float4)(0.0f);                                                         \
        float z_ = z_background;                                                              \
        if ((t) >= 0.0f) {                                                                     \
            p_ = im_at(r, t);                                                                  \
            n_ = im_normal(&(fld), p_, (r).d);                                                 \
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
    int3 bc = b.xyz / bin_bricks;
    int bin = (bc.z * bin_dims.y + bc.y) * bin_dims.x + bc.x;
    out[k] = im_classify(im_box_bounds(&fld, bin, lo, lo + brick_size), nlo, nhi, threshold);
}

#if IM_METHOD == IM_METHOD_GRID

/* Corner values F - T of each kept brick, (IM_BRICK+1)^3 per brick, x fastest. */
__kernel void im_eval_corners(IM_FIELD_ARGS, __global const int4 *bricks, const int n,
                              const float cell, __global float *corners)
{
    int gid = get_global_id(0);
    if (gid >= n * IM_BRICK_CORNERS) return;
    IM_FIELD_FILL(fld);
    int slot = gid / IM_BRICK_CORNERS, c = gid % IM_BRICK_CORNERS;
    const int E = IM_BRICK + 1;
    int3 lc = (int3)(c % E, (c / E) % E, c / (E * E));
    float3 p = convert_float3(bricks[slot].xyz * IM_BRICK + lc) * cell;
    corners[gid] = im_field(&fld, p) - threshold;
}

/* alive[k] = 1 when brick k's corners are not all of one sign (then some cell's are not), and
 * masks[k] holds one bit per cell of brick k: set when that cell's 8 corners differ in sign. */
__kernel void im_alive_bricks(__global const float *corners, const int n, __global uchar *alive,
                              __global uint *masks)
{
    int k = get_global_id(0);
    if (k >= n) return;
    __global const float *c = corners + (size_t)k * IM_BRICK_CORNERS;
    const int E = IM_BRICK + 1;
    uint any = 0;
    for (int w = 0; w < IM_MASK_WORDS; ++w) {
        uint bits = 0;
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
        }
        masks[(size_t)k * IM_MASK_WORDS + w] = bits;
        any |= bits;
    }
    alive[k] = any != 0;
}

/* Marches the trilinear interpolant of one alive cell over [ta, tb]; returns the hit t or -1. */
inline float im_march_cell(const im_field_t *fld, im_ray_t r, const float c[8], float3 cell_lo,
                           float inv_cell, float ta, float tb, int substeps, int bisect_iters,
                           int refine_iters, int *cost)
{
#define IM_TRI(t) im_trilerp(c, clamp((im_at(r, (t)) - cell_lo) * inv_cell, 0.0f, 1.0f))
    float fa = IM_TRI(ta);
    float sa = ta;
    ++*cost;
    for (int k = 1; k <= substeps; ++k) {
        float sb = k == substeps ? tb : mix(ta, tb, (float)k / (float)substeps);
        float fb = IM_TRI(sb);
        ++*cost;
        if ((fa > 0.0f) != (fb > 0.0f)) {
            /* bisection on the interpolant */
            float lo = sa, hi = sb;
            int in_lo = fa > 0.0f;
            for (int it = 0; it < bisect_iters; ++it) {
                float m = 0.5f * (lo + hi);
                if ((IM_TRI(m) > 0.0f) == in_lo) lo = m; else hi = m;
            }
            *cost += bisect_iters;
            float t = 0.5f * (lo + hi);
            if (refine_iters == 0)
                return t;
            t = im_refine_true(fld, r, t, in_lo, 0.5f * (sb - sa), refine_iters,
                               IM_REFINE_TOL / inv_cell, cost);
            if (t >= 0.0f)
                return t;
            /* F has no crossing near the interpolant's: a spurious one (the interpolant
             * overshoots T next to steep values); the ray goes on */
        }
        fa = fb;
        sa = sb;
    }
    return -1.0f;
#undef IM_TRI
}

/* The grid method, one work-item per pixel of rows [row0, row0 + global_size(1)). */
__kernel void im_render_grid(IM_FIELD_ARGS, IM_CAMERA_ARGS, const float cell, const int4 bdims,
                             __global const int *brick_table, __global const float *corners,
                             __global const uint *masks,
                             const int substeps, const int bisect_iters, const int refine_iters,
                             const float z_background, IM_OUT_ARGS)
{
    int i = get_global_id(0), j = row0 + get_global_id(1);
    if (i >= width || j >= height) return;
    size_t pix = (size_t)j * width + i;
    IM_FIELD_FILL(fld);
    im_ray_t r = im_camera_ray(i, j, width, height, cam_o, cam_f, cam_r, cam_u, tan_xy);
    const float bsize = cell * IM_BRICK;
    const float inv_cell = 1.0f / cell;
    float t0 = t_near, t1 = t_far, hit = -1.0f;
    int cost = 0;
    if (im_clip_box(r, (float3)(0.0f), convert_float3(bdims.xyz) * bsize, &t0, &t1)) {
        im_dda_t bd;
        int3 blo = (int3)(0), bhi = bdims.xyz - 1;
        im_dda_init(&bd, r, t0, bsize, blo, bhi);
        int guard = bdims.x + bdims.y + bdims.z + 3;
        while (guard-- > 0) {
            float tb_out = fmin(im_dda_exit(&bd), t1);
            int slot = brick_table[(bd.cell.z * bdims.y + bd.cell.y) * bdims.x + bd.cell.x];
            if (slot >= 0 && tb_out > bd.t) {
                __global const float *bc = corners + (size_t)slot * IM_BRICK_CORNERS;
                __global const uint *bm = masks + (size_t)slot * IM_MASK_WORDS;
                int3 clo = bd.cell * IM_BRICK, chi = clo + (IM_BRICK - 1);
                im_dda_t cd;
                im_dda_init(&cd, r, bd.t, cell, clo, chi);
                for (int cguard = 3 * IM_BRICK + 3; cguard > 0; --cguard) {
                    float tc_out = fmin(im_dda_exit(&cd), tb_out);
                    int3 l = cd.cell - clo;
                    int li = (l.z * IM_BRICK + l.y) * IM_BRICK + l.x;
                    /* the alive mask spares the 8 corner loads of cells without a crossing */
                    if (tc_out > cd.t && ((bm[li >> 5] >> (li & 31)) & 1u)) {
                        const int E = IM_BRICK + 1;
                        int base = (l.z * E + l.y) * E + l.x;
                        float c[8] = {bc[base], bc[base + 1], bc[base + E], bc[base + E + 1],
                                      bc[base + E * E], bc[base + E * E + 1],
                                      bc[base + E * E + E], bc[base + E * E + E + 1]};
                        int pos = 0, neg = 0;
                        for (int k = 0; k < 8; ++k) {
                            if (c[k] > 0.0f) pos = 1; else neg = 1;
                        }
                        if (pos & neg) {
                            hit = im_march_cell(&fld, r, c, convert_float3(cd.cell) * cell,
                                                inv_cell, cd.t, tc_out, substeps, bisect_iters,
                                                refine_iters, &cost);
                            if (hit >= 0.0f) break;
                        }
                    }
                    if (tc_out >= tb_out || !im_dda_step(&cd, clo, chi)) break;
                }
                if (hit >= 0.0f) break;
            }
            if (tb_out >= t1 || !im_dda_step(&bd, blo, bhi)) break;
        }
    }
    IM_WRITE_PIXEL(fld, r, hit, cost);
}

#else /* IM_METHOD_MARCH */

/* Plain ray marching of F with a fixed step over the grid box, then bisection: the baseline. */
__kernel void im_render_march(IM_FIELD_ARGS, IM_CAMERA_ARGS, const float4 box_hi,
                              const float step, const int bisect_iters, const float z_background,
                              IM_OUT_ARGS)
{
    int i = get_global_id(0), j = row0 + get_global_id(1);
    if (i >= width || j >= height) return;
    size_t pix = (size_t)j * width + i;
    IM_FIELD_FILL(fld);
    im_ray_t r = im_camera_ray(i, j, width, height, cam_o, cam_f, cam_r, cam_u, tan_xy);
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

#endif
