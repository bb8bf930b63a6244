/* Inline forms of the builtins the hot loops call, for OpenCL on a CPU.
 *
 * PoCL 3.0 (the pocl-binary-distribution wheel) links its builtin library into a kernel after
 * LLVM's inliner has run, so every fmin, fabs, dot or select in these kernels is an out-of-line
 * call: perf put a fifth of the grid render's time on the 1k soft cloud in _cl_fmin, _cl_fmax,
 * _cl_dot and their kin, and the calls kept the functions around them from being inlined. When
 * clang compiles for a CPU, the names below are redefined as plain OpenCL C, which inlines.
 * Each is the library's own definition on x86, bit for bit: fmin(a, b) is a < b ? a : b, and a
 * when b is a NaN (minss, as the library computes it: IEEE minNum, with b for equal zeros),
 * fmax likewise; dot sums the products left to right, not contracted to fma; clamp is
 * fmin(fmax(x, lo), hi). tests/kernels/test_builtins.py holds them to the library on special
 * values; -DIM_LIBRARY_BUILTINS=1 keeps the library's own. A GPU's compiler inlines its
 * builtins, which map to its instructions: it keeps them.
 *
 * Only the forms these kernels use are given (dot and all of 3-vectors; fmin and fmax of float,
 * float3, float4, float8 and float16, with a scalar second operand too; fabs and sqrt of float
 * and of 4, 8 and 16 lanes; clamp of float, of float3 with scalar bounds and of int3): another form
 * fails to compile rather than change meaning. */
#ifndef IM_BUILTINS_H
#define IM_BUILTINS_H

#if !defined(IM_LIBRARY_BUILTINS) && defined(__clang__) && \
    (defined(__x86_64__) || defined(__aarch64__))
#define IM_INLINE_BUILTINS 1
#endif

#ifdef IM_INLINE_BUILTINS
/* PoCL's headers define some of these as macros of its _cl_ names */
#undef fmin
#undef fmax
#undef min
#undef max
#undef fabs
#undef sqrt
#undef select
#undef dot
#undef clamp
#undef all

#define IM_OVL inline __attribute__((overloadable))
/* vector conditions select per component by their sign bit, as select does */
#define IM_MINMAX(T, U)                                                                        \
    IM_OVL T im_min(T a, U b_) { T b = (T)(b_); return b != b ? a : (a < b ? a : b); }         \
    IM_OVL T im_max(T a, U b_) { T b = (T)(b_); return b != b ? a : (a > b ? a : b); }
IM_MINMAX(float, float)
IM_MINMAX(float3, float3)
IM_MINMAX(float3, float)
IM_MINMAX(float4, float4)
IM_MINMAX(float4, float)
IM_MINMAX(float8, float8)
IM_MINMAX(float8, float)
IM_MINMAX(float16, float16)
IM_MINMAX(float16, float)
IM_MINMAX(int, int)
IM_MINMAX(int3, int3)
IM_MINMAX(int3, int)

IM_OVL float im_fabs(float a) { return as_float(as_uint(a) & 0x7fffffffu); }
IM_OVL float3 im_fabs(float3 a) { return as_float3(as_uint3(a) & 0x7fffffffu); }
IM_OVL float4 im_fabs(float4 a) { return as_float4(as_uint4(a) & 0x7fffffffu); }
IM_OVL float8 im_fabs(float8 a) { return as_float8(as_uint8(a) & 0x7fffffffu); }
IM_OVL float16 im_fabs(float16 a) { return as_float16(as_uint16(a) & 0x7fffffffu); }
IM_OVL float im_sqrt(float a) { return __builtin_sqrtf(a); }
/* per lane (LLVM's SLP vectorizer makes one vector square root of them) */
#define IM_SQRT_LANES(T, n)                                                                    \
    IM_OVL T im_sqrt(T a)                                                                      \
    {                                                                                          \
        for (int i = 0; i < n; ++i) a[i] = __builtin_sqrtf(a[i]);                              \
        return a;                                                                              \
    }
IM_SQRT_LANES(float4, 4)
IM_SQRT_LANES(float8, 8)
IM_SQRT_LANES(float16, 16)

IM_OVL float im_select(float a, float b, int c) { return c ? b : a; }
IM_OVL float3 im_select(float3 a, float3 b, int3 c) { return c ? b : a; }

IM_OVL float im_dot(float3 a, float3 b)
{
#pragma OPENCL FP_CONTRACT OFF
    float3 p = a * b;
    return (p.x + p.y) + p.z;
}

IM_OVL int im_all(int3 v) { return (v.x & v.y & v.z) < 0; }

IM_OVL float im_clamp(float x, float lo, float hi) { return im_min(im_max(x, lo), hi); }
IM_OVL float3 im_clamp(float3 x, float lo, float hi) { return im_min(im_max(x, lo), hi); }
IM_OVL int3 im_clamp(int3 x, int3 lo, int3 hi) { return im_min(im_max(x, lo), hi); }

#define fmin(a, b) im_min(a, b)
#define fmax(a, b) im_max(a, b)
#define min(a, b) im_min(a, b)
#define max(a, b) im_max(a, b)
#define fabs(a) im_fabs(a)
#define sqrt(a) im_sqrt(a)
#define select(a, b, c) im_select(a, b, c)
#define dot(a, b) im_dot(a, b)
#define clamp(x, lo, hi) im_clamp(x, lo, hi)
#define all(v) im_all(v)
#endif

#endif
