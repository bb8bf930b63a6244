/* isomarch kernel configuration: every compile-time knob, its default and its guard.
 *
 * The host (isomarch.server.render.program) turns a frozen KernelSpec into -D defines; only facts
 * that select code are here. Everything that varies per frame (positions, radii, camera, grid
 * size, threshold, noise parameters) is a kernel argument, so one binary serves a whole animation.
 */
#ifndef IM_CONFIG_H
#define IM_CONFIG_H

/* Falloff k(q) of FIELD.md section 2. */
#define IM_FALLOFF_LINEAR 0
#define IM_FALLOFF_SOFT 1
#define IM_FALLOFF_WYVILL 2
#define IM_FALLOFF_BLINN 3
#define IM_FALLOFF_INVERSE_SQUARE 4
#ifndef IM_FALLOFF
#define IM_FALLOFF IM_FALLOFF_SOFT
#endif
#if IM_FALLOFF < 0 || IM_FALLOFF > 4
#error "IM_FALLOFF must be one of IM_FALLOFF_* (0..4)"
#endif
#define IM_COMPACT (IM_FALLOFF <= IM_FALLOFF_WYVILL)

/* 1: the density is multiplied by (1 + a * fbm(p)); 0: no noise code is compiled at all. */
#ifndef IM_NOISE
#define IM_NOISE 0
#endif
#if IM_NOISE != 0 && IM_NOISE != 1
#error "IM_NOISE must be 0 or 1"
#endif

/* Method: 0 = the grid (DDA over cached corner densities), 1 = plain ray marching of F,
 * 2 = segment tracing of F (Lipschitz-safe steps). */
#define IM_METHOD_GRID 0
#define IM_METHOD_MARCH 1
#define IM_METHOD_SEGMENT 2
#ifndef IM_METHOD
#define IM_METHOD IM_METHOD_GRID
#endif
#if IM_METHOD < IM_METHOD_GRID || IM_METHOD > IM_METHOD_SEGMENT
#error "IM_METHOD must be IM_METHOD_GRID (0), IM_METHOD_MARCH (1) or IM_METHOD_SEGMENT (2)"
#endif

/* Grid only, 1: cells whose corners agree but whose bound on F admits a crossing ("maybe"
 * cells) are traced on the true field by segment tracing; 0: no such code. */
#ifndef IM_NO_MISS
#define IM_NO_MISS 0
#endif
#if IM_NO_MISS != 0 && IM_NO_MISS != 1
#error "IM_NO_MISS must be 0 or 1"
#endif
#if IM_NO_MISS && IM_METHOD != IM_METHOD_GRID
#error "IM_NO_MISS is a mode of the grid method"
#endif
#define IM_SEGMENT_CODE (IM_METHOD == IM_METHOD_SEGMENT || IM_NO_MISS)

/* Optional output channels; each adds one output buffer argument to the render kernel. */
#ifndef IM_WANT_N
#define IM_WANT_N 0
#endif
#ifndef IM_WANT_P
#define IM_WANT_P 0
#endif
#ifndef IM_WANT_T
#define IM_WANT_T 0
#endif
#ifndef IM_WANT_COST
#define IM_WANT_COST 0
#endif
#if (IM_WANT_N | IM_WANT_P | IM_WANT_T | IM_WANT_COST) & ~1
#error "IM_WANT_* must be 0 or 1"
#endif

/* Cells along each edge of a brick, the unit of grid storage. */
#ifndef IM_BRICK
#define IM_BRICK 8
#endif
#if IM_BRICK < 2 || IM_BRICK > 16
#error "IM_BRICK must be in [2, 16]"
#endif
#define IM_BRICK_CORNERS ((IM_BRICK + 1) * (IM_BRICK + 1) * (IM_BRICK + 1))

/* Vertices per chunk of a bin (im_types.h): a point's field sums a chunk in IM_LANES-wide
 * vector arithmetic (the host's prep.LANES pads the bins to match). */
#ifndef IM_LANES
#define IM_LANES 8
#endif
#if IM_LANES != 4 && IM_LANES != 8 && IM_LANES != 16
#error "IM_LANES must be 4, 8 or 16"
#endif
#define IM_CHUNK_FLOATS (6 * IM_LANES)
/* Bricks along each edge of a coarse cell: the grid method's occupancy level above the bricks
 * (NanoVDB's HDDA idea), so a ray crosses empty or deep-inside space a coarse cell a step. */
#ifndef IM_COARSE
#define IM_COARSE 4
#endif
#if IM_COARSE < 1 || IM_COARSE > 64
#error "IM_COARSE must be in [1, 64]"
#endif
/* 32-bit words of a brick's alive-cell mask (one bit per cell, x fastest); the sign mask of the
 * same size follows it. */
#define IM_MASK_WORDS ((IM_BRICK * IM_BRICK * IM_BRICK + 31) / 32)

/* Brick table entries of bricks without stored corners (slots are >= 0): the side of T the
 * whole brick is on, so the ray's sign sequence runs on through it. */
#define IM_SLOT_OUTSIDE (-1)
#define IM_SLOT_INSIDE (-2)

/* The true-field search around an interpolant root starts with a step of this many cells and
 * doubles seven times (im_refine_true), so it reaches 127/32 ~ 4 cells on each side. */
#define IM_SEARCH_STEP (1.0f / 32.0f)

/* An alive cell whose interpolant comes within this fraction of its corner range of T along the
 * ray, without crossing, has F probed at the closest approach (a grazing ray at a silhouette,
 * where F crosses T over a chord shorter than the interpolation error can show). */
#define IM_GRAZE 0.05f

/* Mask sets per stored brick: alive, inside, and in the no-miss mode maybe. */
#define IM_MASK_SETS (2 + IM_NO_MISS)
/* 2x2x2 blocks of cells per brick. In the no-miss mode a brick's masks are followed by two
 * floats per block (as their bits): how far the trilinear interpolant of F's corners can fall
 * below F, then above it, over the block's cells (INFINITY: not known), which lets a ray skip an
 * alive or maybe cell whose interpolant stays further than that from T. */
#define IM_BLOCKS ((IM_BRICK / 2) * (IM_BRICK / 2) * (IM_BRICK / 2))
/* 32-bit words per stored brick of the masks buffer */
#define IM_MASK_STRIDE (IM_MASK_SETS * IM_MASK_WORDS + IM_NO_MISS * 2 * IM_BLOCKS)
/* No-miss mode: the smallest segment-tracing step in a maybe cell, in cells, and the most steps
 * one cell may take (a grazing ray samples every IM_NO_MISS_STEP cells at worst). */
#define IM_NO_MISS_STEP (1.0f / 256.0f)
#define IM_NO_MISS_MAX_STEPS 1024

/* The grid's polish on the true field (Newton, regula falsi) stops once its bracket is this many
 * cells long, or IM_T_ULPS float32 steps of t where that is more (im_t_tol): at the coarsest
 * grid "auto" picks (20 cells) about 5e-7 of the box, so a coarse grid's depth is as exact as
 * a fine one's; in practice t's resolution is the bound at every resolution. */
#define IM_REFINE_TOL 1e-5f

/* The least tolerance of a polish in t, in float32 steps of t (FLT_EPSILON |t|): Newton's
 * confirming bracket is +-tol/2 around its root, which must not round to one point. */
#define IM_T_ULPS 8.0f

/* The singular floor of inverse_square: k(q) = 1 / max(q, IM_Q_FLOOR) (FIELD.md). */
#define IM_Q_FLOOR 1e-12f

/* The builtins of the hot loops, inlined where the compiler allows (im_builtins.h);
 * -DIM_LIBRARY_BUILTINS=1: the OpenCL library's own. */
#include "im_builtins.h"

#endif
