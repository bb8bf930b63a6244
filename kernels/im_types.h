/* Structs shared by the kernel files. None crosses the host boundary: kernels take plain
 * arguments and pack them into these private structs, so no host/device layout must agree. */
#ifndef IM_TYPES_H
#define IM_TYPES_H

/* IM_LANES floats (ints): the vector arithmetic of one bin chunk */
#if IM_LANES == 4
typedef float4 im_lanes_t;
typedef int4 im_lanes_int_t;
#elif IM_LANES == 8
typedef float8 im_lanes_t;
typedef int8 im_lanes_int_t;
#else
typedef float16 im_lanes_t;
typedef int16 im_lanes_int_t;
#endif
/* Row r of the bin chunk whose first float is at c (see im_field_t): IM_LANES floats at a
 * multiple of their own size from the buffer's base (a chunk is 6 such vectors), so one plain
 * vector load (vloadn would be an out-of-line call on PoCL). */
#define im_chunk_row(c, r) (((__global const im_lanes_t *)(c))[r])

/* The binned base mesh: bins tile the grid box; bin b lists, contiguously, a copy of every
 * vertex whose (tail-cut) support overlaps it, in chunks of IM_LANES vertices (the last one
 * padded with vertices whose term is 0 everywhere: q_cut = 0). A chunk is IM_CHUNK_FLOATS
 * floats: IM_LANES each of x, y, z (the position in the local frame), 1 / R^2, the strength s
 * and q_cut (the term is 0 for q >= q_cut), so a point's field, and a box's bounds, sum a
 * chunk in IM_LANES-wide vector arithmetic (im_field.cl, im_grid.cl, im_segment.cl). */
typedef struct {
    __global const int *bin_start;    /* nbins + 1 offsets into chunks, in chunks */
    __global const float *chunks;     /* the chunks, IM_CHUNK_FLOATS floats each */
    float inv_bin;                    /* 1 / bin edge length */
    int4 bin_dims;                    /* bins along x, y, z */
    float threshold;                  /* T */
    float sharpness;                  /* Blinn's b */
#if IM_NOISE
    __global const float4 *noise_off; /* per octave o, at 2o: fraction of f l^o origin + offset,
                                         scale f l^o in w; at 2o + 1: its cell mod 256 */
    float noise_amp;                  /* a */
    float noise_gain;                 /* g */
    int noise_octaves;                /* O */
    float4 noise_lip;                 /* x: max |1 + a fbm|; y: its slope along an axis (times
                                       * |d|_1 along d); z, w: its second derivative along d is
                                       * at most z + w (|d|_1^2 - 1) */
#endif
} im_field_t;

/* Where a segment trace (im_segment.cl) stands: at t, g = F - T and its slope (NAN: not known),
 * and the next segment to try. A trace that ends without a crossing leaves it at its end, so a
 * trace that goes on from there (the no-miss mode's next cell) needs no new evaluation. */
typedef struct {
    float t, g, slope, delta;
} im_seg_state_t;

/* One ray in the local frame. */
typedef struct {
    float3 o;
    float3 d;   /* unit length */
} im_ray_t;

#endif
