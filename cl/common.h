/* Shared helpers for nif_cl kernels.  OpenCL C 1.2, no vendor extensions required.
 * Write a*b+c, not fma()/mad(): some CPU drivers (PoCL 3.0) do not inline those builtins.
 *
 * Every macro here is defined once for all kernel files (each behind #ifndef, so a -D
 * define can override it).  They are plain selects, comparisons and scalar accesses, not
 * the fabs/fmin/fmax/clamp/vload3/vstore3 builtins: PoCL 3.0 does not inline those
 * (README, "Measurements behind design choices").  Exact for finite values; arguments
 * are evaluated more than once: pass plain values. */
#ifndef NIF_CL_COMMON_H
#define NIF_CL_COMMON_H

#define NIF_INF (INFINITY)

/* Force inlining (a GNU/clang attribute that clang-based OpenCL compilers accept): PoCL
 * otherwise leaves large helpers as calls, and splits the float8/float16 values of helpers
 * that hold them into halves. */
#ifndef NIF_INLINE
#define NIF_INLINE inline __attribute__((always_inline))
#endif

/* |x|, min, max, clamp to [0, 1] (scalars, or componentwise on vectors of the same type) */
#ifndef NIF_ABS
#define NIF_ABS(x) ((x) < 0.0f ? -(x) : (x))
#endif
#ifndef NIF_MIN
#define NIF_MIN(a, b) ((a) < (b) ? (a) : (b))
#endif
#ifndef NIF_MAX
#define NIF_MAX(a, b) ((a) > (b) ? (a) : (b))
#endif
#ifndef NIF_CLAMP01
#define NIF_CLAMP01(x) ((x) < 0.0f ? 0.0f : ((x) > 1.0f ? 1.0f : (x)))
#endif
/* componentwise min / max of two float3 */
#ifndef NIF_MIN3
#define NIF_MIN3(a, b) (float3)((a).x < (b).x ? (a).x : (b).x, (a).y < (b).y ? (a).y : (b).y, (a).z < (b).z ? (a).z : (b).z)
#endif
#ifndef NIF_MAX3
#define NIF_MAX3(a, b) (float3)((a).x > (b).x ? (a).x : (b).x, (a).y > (b).y ? (a).y : (b).y, (a).z > (b).z ? (a).z : (b).z)
#endif

/* float3 i of a packed float[3n] array p, loaded / stored (v) with plain scalar accesses:
 * the same values as vload3/vstore3, which are calls on PoCL 3.0 (not inlined). */
#ifndef NIF_LD3
#define NIF_LD3(i, p) ((float3)((p)[3 * (size_t)(i)], (p)[3 * (size_t)(i) + 1], (p)[3 * (size_t)(i) + 2]))
#endif
#ifndef NIF_ST3
#define NIF_ST3(v, i, p) do { const float3 _v = (v); (p)[3 * (size_t)(i)] = _v.x; \
    (p)[3 * (size_t)(i) + 1] = _v.y; (p)[3 * (size_t)(i) + 2] = _v.z; } while (0)
#endif

/* The float bit pattern u (uint) is Inf or NaN: exponent bits all ones (a bit test, immune
 * to fast-math isfinite folding). */
#ifndef NIF_NONFINITE_BITS
#define NIF_NONFINITE_BITS(u) (((u) & 0x7f800000u) == 0x7f800000u)
#endif

/* Float atomic add as a compare-exchange loop on the bit pattern (OpenCL 1.2 core). */
inline void atomic_add_float_global(volatile __global float *addr, float val)
{
    union { unsigned int u; float f; } old_v, new_v;
    do {
        old_v.f = *addr;
        new_v.f = old_v.f + val;
    } while (atomic_cmpxchg((volatile __global unsigned int *)addr, old_v.u, new_v.u) != old_v.u);
}

#endif
