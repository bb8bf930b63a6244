/* Structs shared by the kernel files. None crosses the host boundary: kernels take plain
 * arguments and pack them into these private structs, so no host/device layout must agree. */
#ifndef IM_TYPES_H
#define IM_TYPES_H

/* The binned base mesh: bins tile the grid box; bin b lists, contiguously, a copy of every
 * vertex whose (tail-cut) support overlaps it. */
typedef struct {
    __global const int *bin_start;    /* nbins + 1 offsets into vtx / vsq */
    __global const float4 *vtx;       /* xyz: position in the local frame, w: 1 / R^2 */
    __global const float2 *vsq;       /* x: strength s, y: q beyond which the term is 0 */
    float inv_bin;                    /* 1 / bin edge length */
    int4 bin_dims;                    /* bins along x, y, z */
    float threshold;                  /* T */
    float sharpness;                  /* Blinn's b */
#if IM_NOISE
    __global const float4 *noise_off; /* per octave: (f l^o origin + offset) mod 256, scale in w */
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
