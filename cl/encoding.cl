/* PE∘hash-grid encoding psi(x) = phi(gamma(x)): forward, backward into the tables, flags.
 *
 * Host side and the full convention: nif_cl/encoding.py; float64 twin:
 * nif_cl/reference/encoding.py.  Summary of what the kernels assume:
 *   gamma(x): N_GAMMA = 2*N_FREQ+1 points: g=0 -> x; g=1+2k -> (sin(f_k x)+1)/2,
 *             g=2+2k -> (cos(f_k x)+1)/2, f_k = FREQ_SCALE * 2^k.
 *   phi level l: res = LEVEL_RES[l]; x clamped to [0,1] (NaN -> 0); pos = x*res (one float
 *             product); i0 = min(floor(pos), res-1); u = pos - i0 in [0,1]; vertices i0 and
 *             i0+1 per axis; trilinear weights, corner c = dx + 2dy + 4dz;
 *             dense levels: idx = ix + (res+1)*(iy + (res+1)*iz);
 *             hashed levels: idx = (ix ^ iy*2654435761 ^ iz*805459861) mod 2^LOG2_T (uint32).
 *   table:    params[offset + (LEVEL_OFFSET[l] + idx)*N_FEAT + f].
 *   output:   inputs[n*stride + col + ((p*N_GAMMA + g)*N_LEVELS + l)*N_FEAT + f].
 *
 * Each work-item handles VEC consecutive points (flattened index n*P + p) with OpenCL vector
 * types (VEC = 1 is plain scalar code, for GPUs; CPUs get 8 lanes in the forward pass: PoCL
 * does not vectorize this body across work-items by itself, its SLP pass gets there first).  Table reads and gradient writes are
 * per-lane scalar accesses.  The code avoids builtin calls in the hot path (fmin, floor,
 * sincos, min: PoCL 3.0 does not inline them) and uses comparisons, conversions and an
 * inline polynomial sin/cos instead.
 *
 * Defaults below are the default EncodingConfig (F=3, L=2, N0=64, b=2, Fdim=3, T=2^16).
 */
#include "common.h"

#ifndef N_FREQ
#define N_FREQ 3
#endif
#ifndef FREQ_SCALE
#define FREQ_SCALE 3.14159265358979f
#endif
#ifndef N_LEVELS
#define N_LEVELS 2
#endif
#ifndef N_FEAT
#define N_FEAT 3
#endif
#ifndef LOG2_T
#define LOG2_T 16
#endif
#ifndef LEVEL_RES
#define LEVEL_RES {64, 128}
#endif
#ifndef LEVEL_DENSE
#define LEVEL_DENSE {0, 0}
#endif
#ifndef LEVEL_OFFSET
#define LEVEL_OFFSET {0, 65536}
#endif
#ifndef VEC
#define VEC 1
#endif

/* The helpers are NIF_INLINE (cl/common.h): PoCL otherwise leaves large helpers as calls. */

#define N_GAMMA (2 * N_FREQ + 1)
#define N_OUT_POINT (N_GAMMA * N_LEVELS * N_FEAT)
#define HASH_MASK ((uint)((1ul << LOG2_T) - 1ul))

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#if VEC == 1
typedef float vfloat;
typedef int vint;
typedef uint vuint;
#define TO_VINT(x) ((int)(x))
#define TO_VUINT(x) ((uint)(x))
#define TO_VFLOAT(x) ((float)(x))
#define AS_VFLOAT(x) as_float(x)
#define AS_VUINT(x) as_uint(x)
#elif VEC == 2 || VEC == 4 || VEC == 8
typedef CAT(float, VEC) vfloat;
typedef CAT(int, VEC) vint;
typedef CAT(uint, VEC) vuint;
#define TO_VINT(x) CAT(convert_int, VEC)(x)
#define TO_VUINT(x) CAT(convert_uint, VEC)(x)
#define TO_VFLOAT(x) CAT(convert_float, VEC)(x)
#define AS_VFLOAT(x) CAT(as_float, VEC)(x)
#define AS_VUINT(x) CAT(as_uint, VEC)(x)
#else
#error "VEC must be 1, 2, 4 or 8 (16 lanes made the unrolled body too large to help)"
#endif
/* Lane access through unions (well defined in OpenCL C, as in C99). */
typedef union { vfloat v; float a[VEC]; } ufloat;
typedef union { vuint v; uint a[VEC]; } uuint;

__constant int lvl_res[N_LEVELS] = LEVEL_RES;
__constant int lvl_dense[N_LEVELS] = LEVEL_DENSE;
__constant int lvl_off[N_LEVELS] = LEVEL_OFFSET;

/* Cell of one axis: returns u, sets i0 (see the header comment).  x > 0 is false for NaN, so
 * NaN -> 0; for pos >= 0 the conversion to an integer is floor. */
NIF_INLINE vfloat cell_axis(vfloat x, int res, vuint *i0)
{
    vfloat xc = (x > 0.0f) ? x : (vfloat)0.0f;
    xc = (xc < 1.0f) ? xc : (vfloat)1.0f;
    vfloat pos = xc * (float)res;
    vint i = TO_VINT(pos);
    i = (i < res - 1) ? i : (vint)(res - 1);
    *i0 = TO_VUINT(i);
    return pos - TO_VFLOAT(i);
}

NIF_INLINE vuint vertex_index(int l, vuint ix, vuint iy, vuint iz)
{
    if (lvl_dense[l]) {
        uint s = (uint)lvl_res[l] + 1u;
        return ix + s * (iy + s * iz);
    }
    return (ix ^ (iy * 2654435761u) ^ (iz * 805459861u)) & HASH_MASK;
}

/* sin and cos of a.  Quadrant reduction a = q*pi/2 + r, |r| <= pi/4, with a three-part
 * Cody-Waite pi/2, then Taylor polynomials (degree 9 sin, 8 cos, truncation error < 3e-8 on
 * |r| <= pi/4): within a few float32 ulps of the true sin/cos of the float32 argument for
 * |a| < 2^15 or so.  Beyond that the float32 argument itself is coarser than the period. */
NIF_INLINE vfloat sincos_poly(vfloat a, vfloat *cosv)
{
    vfloat t = a * 0.636619772367581343f;                     /* 2/pi */
    vint q = TO_VINT(t + ((t >= 0.0f) ? (vfloat)0.5f : (vfloat)-0.5f));   /* round */
    vfloat fq = TO_VFLOAT(q);
    vfloat r = a - fq * 1.5703125f;
    r = r - fq * 4.837512969970703125e-4f;
    r = r - fq * 7.54978995489188216e-8f;
    vfloat r2 = r * r;
    vfloat s = r * (1.0f + r2 * (-1.66666667e-1f + r2 * (8.33333333e-3f
               + r2 * (-1.98412698e-4f + r2 * 2.75573192e-6f))));
    vfloat c = 1.0f + r2 * (-0.5f + r2 * (4.16666667e-2f + r2 * (-1.38888889e-3f
               + r2 * 2.48015873e-5f)));
    /* quadrant q mod 4: sin = (s, c, -s, -c), cos = (c, -s, -c, s) */
    vint odd = (q & 1) != 0;
    vfloat sv = odd ? c : s;
    vfloat cv = odd ? s : c;
    sv = ((q & 2) != 0) ? -sv : sv;
    cv = (((q + 1) & 2) != 0) ? -cv : cv;
    *cosv = cv;
    return sv;
}

/* Component g of gamma(x) for one axis value (g is a compile-time constant after unrolling). */
NIF_INLINE void gamma_points(vfloat x, vfloat y, vfloat z, vfloat *gx, vfloat *gy, vfloat *gz)
{
    gx[0] = x; gy[0] = y; gz[0] = z;
    #pragma unroll
    for (int k = 0; k < N_FREQ; ++k) {
        float f = FREQ_SCALE * (float)(1 << k);
        vfloat cx, cy, cz;
        vfloat sx = sincos_poly(f * x, &cx);
        vfloat sy = sincos_poly(f * y, &cy);
        vfloat sz = sincos_poly(f * z, &cz);
        gx[1 + 2 * k] = sx * 0.5f + 0.5f;
        gy[1 + 2 * k] = sy * 0.5f + 0.5f;
        gz[1 + 2 * k] = sz * 0.5f + 0.5f;
        gx[2 + 2 * k] = cx * 0.5f + 0.5f;
        gy[2 + 2 * k] = cy * 0.5f + 0.5f;
        gz[2 + 2 * k] = cz * 0.5f + 0.5f;
    }
}

/* Corner c of a cell: table float index (entry * N_FEAT, level offset included) and weight. */
NIF_INLINE vfloat corner(int l, int c, vuint ix, vuint iy, vuint iz, vfloat ux, vfloat uy,
                         vfloat uz, vuint *fidx)
{
    const uint dx = c & 1, dy = (c >> 1) & 1, dz = c >> 2;
    vfloat w = (dx ? ux : 1.0f - ux) * (dy ? uy : 1.0f - uy) * (dz ? uz : 1.0f - uz);
    *fidx = (vertex_index(l, ix + dx, iy + dy, iz + dz) + (uint)lvl_off[l]) * (uint)N_FEAT;
    return w;
}

/* Load the VEC points starting at flat index base (lanes past total repeat the last point). */
NIF_INLINE void load_points(const __global float *points, int base, int total,
                            vfloat *x, vfloat *y, vfloat *z)
{
    ufloat ux, uy, uz;
    #pragma unroll
    for (int i = 0; i < VEC; ++i) {
        int g = base + i < total ? base + i : total - 1;
        ux.a[i] = points[3 * g];
        uy.a[i] = points[3 * g + 1];
        uz.a[i] = points[3 * g + 2];
    }
    *x = ux.v; *y = uy.v; *z = uz.v;
}

/* Forward.  One work-item per VEC consecutive points; points (N*P, 3), valid (N*P) uchar
 * (read only when has_valid; pass any 1-byte buffer otherwise).  Padding lanes past the end
 * redo the last point (same values to the same place); invalid points write zeros, and their
 * coordinates are clamped, so garbage in padded slots still indexes inside the table. */
/* float16 bits (one per lane, in the low 16 bits) -> float32, exactly, for every finite
 * half (the tables hold no inf or NaN: tables_to_half refuses them), with lane-parallel
 * integer operations and no denormal anywhere: the 15 exponent-and-mantissa bits go to bits
 * 13..27 and the exponent is rebiased 15 -> 127 (+ 112 << 23), which is the value of a
 * normal half; a subnormal half m * 2^-24 (exponent bits 0) comes out as 2^-15 (1 + m/1024),
 * and one more exponent step minus 2^-14 gives m * 2^-24 exactly (Sterbenz: the difference
 * of two floats within a factor 2); the sign bit goes back on last.  PoCL's vload_half, one
 * scalar call per value, made the float16 forward 4-6x slower than the float32 one; this
 * decode 1.5x (bench/bench_half_decode.py, README). */
NIF_INLINE vfloat half_bits_to_vfloat(const vuint h)
{
    const vuint u = ((h & 0x7fffu) << 13) + 0x38000000u;
    const vfloat nrm = AS_VFLOAT(u);
    const vfloat sub = AS_VFLOAT(u + 0x00800000u) - 0x1p-14f;
    const vfloat v = ((h & 0x7c00u) != 0u) ? nrm : sub;
    return AS_VFLOAT(AS_VUINT(v) | ((h & 0x8000u) << 16));
}

/* HALF_BITS (a -D define, default 1): float16 tables are decoded with half_bits_to_vfloat
 * from their 16-bit patterns; 0: with the core OpenCL 1.2 vload_half (no cl_khr_fp16
 * needed), for devices that convert in hardware.  Both are exact, so they agree bit for
 * bit; the host picks 1 on CPU devices and 0 elsewhere (Encoding.half_decode). */
#ifndef HALF_BITS
#define HALF_BITS 1
#endif

/* The VEC table values e.a[i] + f of the float32 tables (tabf) or, when is_half (a
 * compile-time constant at both call sites, so the branch folds away), of the float16 tables
 * (tabh: their 16-bit patterns, read as HALF_BITS says). */
NIF_INLINE vfloat table_gather(const __global float *tabf, const __global ushort *tabh,
                               const int is_half, const uuint e, const int f)
{
    ufloat t;
    if (!is_half) {
        #pragma unroll
        for (int i = 0; i < VEC; ++i) t.a[i] = tabf[e.a[i] + f];
        return t.v;
    }
#if HALF_BITS
    uuint hb;
    #pragma unroll
    for (int i = 0; i < VEC; ++i) hb.a[i] = (uint)tabh[e.a[i] + f];
    return half_bits_to_vfloat(hb.v);
#else
    #pragma unroll
    for (int i = 0; i < VEC; ++i) t.a[i] = vload_half(e.a[i] + f, (const __global half *)tabh);
    return t.v;
#endif
}

NIF_INLINE void forward_block(const __global float *tabf, const __global ushort *tabh,
                              const int is_half, const __global float *points,
                              const __global uchar *valid, const int has_valid,
                              __global float *inputs, const int stride, const int col,
                              const int n_samples, const int n_points)
{
    const int total = n_samples * n_points;
    const int base = (int)get_global_id(0) * VEC;
    if (base >= total) return;
    size_t row[VEC];
    int ok[VEC];
    #pragma unroll
    for (int i = 0; i < VEC; ++i) {
        int g = base + i < total ? base + i : total - 1;
        int n = g / n_points;
        row[i] = (size_t)n * (size_t)stride + (size_t)col + (size_t)(g - n * n_points) * N_OUT_POINT;
        ok[i] = (!has_valid) | (valid[has_valid ? g : 0] != 0);
    }
    vfloat x, y, z;
    load_points(points, base, total, &x, &y, &z);
    vfloat gx[N_GAMMA], gy[N_GAMMA], gz[N_GAMMA];
    gamma_points(x, y, z, gx, gy, gz);
    #pragma unroll
    for (int g = 0; g < N_GAMMA; ++g) {
        #pragma unroll
        for (int l = 0; l < N_LEVELS; ++l) {
            vuint ix, iy, iz;
            const int res = lvl_res[l];
            vfloat ux = cell_axis(gx[g], res, &ix);
            vfloat uy = cell_axis(gy[g], res, &iy);
            vfloat uz = cell_axis(gz[g], res, &iz);
            ufloat acc[N_FEAT];
            #pragma unroll
            for (int f = 0; f < N_FEAT; ++f) acc[f].v = (vfloat)0.0f;
            #pragma unroll
            for (int c = 0; c < 8; ++c) {
                uuint e;
                vfloat w = corner(l, c, ix, iy, iz, ux, uy, uz, &e.v);
                #pragma unroll
                for (int f = 0; f < N_FEAT; ++f)
                    acc[f].v = w * table_gather(tabf, tabh, is_half, e, f) + acc[f].v;
            }
            #pragma unroll
            for (int i = 0; i < VEC; ++i) {
                __global float *o = inputs + row[i] + (g * N_LEVELS + l) * N_FEAT;
                #pragma unroll
                for (int f = 0; f < N_FEAT; ++f) o[f] = ok[i] ? acc[f].a[i] : 0.0f;
            }
        }
    }
}

__kernel void encode_forward(const __global float *params, const int offset,
                             const __global float *points,
                             const __global uchar *valid, const int has_valid,
                             __global float *inputs, const int stride, const int col,
                             const int n_samples, const int n_points)
{
    forward_block(params + offset, (const __global ushort *)0, 0, points, valid, has_valid,
                  inputs, stride, col, n_samples, n_points);
}

/* The same forward reading float16 tables (EncodingConfig.table_dtype = "float16"):
 * tables16[offset + ...] in the float layout's order, one half (its 16 bits) per float. */
__kernel void encode_forward_half(const __global ushort *tables16, const int offset,
                                  const __global float *points,
                                  const __global uchar *valid, const int has_valid,
                                  __global float *inputs, const int stride, const int col,
                                  const int n_samples, const int n_points)
{
    forward_block((const __global float *)0, tables16 + offset, 1, points, valid, has_valid,
                  inputs, stride, col, n_samples, n_points);
}

/* out[i] = params[offset + i] rounded to the nearest float16 (ties to even: vstore_half_rte,
 * as numpy's astype(float16)); bad[0] counts the values that are not finite after rounding
 * (float32 beyond +-65504 overflows; NaN stays NaN).  One work-item per value. */
__kernel void tables_to_half(const __global float *params, const int offset,
                             __global half *out, const int n, volatile __global int *bad)
{
    const int i = (int)get_global_id(0);
    if (i >= n) return;
    vstore_half_rte(params[offset + i], (size_t)i, out);
    const uint r = as_uint(vload_half((size_t)i, out));   /* bits: no reliance on IEEE compares */
    if ((r & 0x7f800000u) == 0x7f800000u) atomic_inc(bad);
}

/* Scatter the gradients of the VEC points at flat indices [base, base+VEC) (lanes with
 * live[i] == 0 are skipped) into gtab, atomically or with plain adds. */
NIF_INLINE void backward_block(__global float *gtab, const __global float *points,
                               const __global float *d_inputs, const int stride,
                               const int col, const int n_points, const int base,
                               const int total, const int *live, const int use_atomic)
{
    size_t row[VEC];
    #pragma unroll
    for (int i = 0; i < VEC; ++i) {
        int g = base + i < total ? base + i : total - 1;
        int n = g / n_points;
        row[i] = (size_t)n * (size_t)stride + (size_t)col + (size_t)(g - n * n_points) * N_OUT_POINT;
    }
    vfloat x, y, z;
    load_points(points, base, total, &x, &y, &z);
    vfloat gx[N_GAMMA], gy[N_GAMMA], gz[N_GAMMA];
    gamma_points(x, y, z, gx, gy, gz);
    #pragma unroll
    for (int g = 0; g < N_GAMMA; ++g) {
        #pragma unroll
        for (int l = 0; l < N_LEVELS; ++l) {
            vuint ix, iy, iz;
            const int res = lvl_res[l];
            vfloat ux = cell_axis(gx[g], res, &ix);
            vfloat uy = cell_axis(gy[g], res, &iy);
            vfloat uz = cell_axis(gz[g], res, &iz);
            ufloat dg[N_FEAT];
            #pragma unroll
            for (int i = 0; i < VEC; ++i) {
                const __global float *d = d_inputs + row[i] + (g * N_LEVELS + l) * N_FEAT;
                #pragma unroll
                for (int f = 0; f < N_FEAT; ++f) dg[f].a[i] = live[i] ? d[f] : 0.0f;
            }
            #pragma unroll
            for (int c = 0; c < 8; ++c) {
                uuint e;
                ufloat w;
                w.v = corner(l, c, ix, iy, iz, ux, uy, uz, &e.v);
                #pragma unroll
                for (int f = 0; f < N_FEAT; ++f) {
                    ufloat v;
                    v.v = w.v * dg[f].v;
                    for (int i = 0; i < VEC; ++i) {
                        if (v.a[i] == 0.0f) continue;   /* dead lane, zero weight or zero grad */
                        __global float *p = gtab + e.a[i] + f;
                        if (use_atomic) atomic_add_float_global(p, v.a[i]);
                        else *p += v.a[i];
                    }
                }
            }
        }
    }
}

/* Backward, mode (a): compare-exchange float atomics straight into grads; one work-item per
 * VEC consecutive points. */
__kernel void encode_backward_atomic(__global float *grads, const int offset,
                                     const __global float *points,
                                     const __global uchar *valid, const int has_valid,
                                     const __global float *d_inputs, const int stride,
                                     const int col, const int n_samples, const int n_points)
{
    const int total = n_samples * n_points;
    const int base = (int)get_global_id(0) * VEC;
    if (base >= total) return;
    int live[VEC];
    #pragma unroll
    for (int i = 0; i < VEC; ++i) {
        int g = base + i;
        live[i] = g < total && ((!has_valid) || valid[g] != 0);
    }
    backward_block(grads + offset, points, d_inputs, stride, col, n_points, base, total, live, 1);
}

/* Backward, mode (b): work-item w owns a private copy of the gradient table (copy 0 is grads
 * itself, copy w > 0 is scratch[(w-1)*n_table ...]) and walks a contiguous chunk of points
 * with plain adds.  Launch with local size 1 (no two work-items of one work-group may share
 * a copy), then run reduce_copies. */
__kernel void encode_backward_private(__global float *grads, const int offset,
                                      __global float *scratch, const int n_table,
                                      const __global float *points,
                                      const __global uchar *valid, const int has_valid,
                                      const __global float *d_inputs, const int stride,
                                      const int col, const int n_samples, const int n_points)
{
    const int w = (int)get_global_id(0);
    const int nw = (int)get_global_size(0);
    const int total = n_samples * n_points;
    int chunk = (total + nw - 1) / nw;
    chunk = (chunk + VEC - 1) / VEC * VEC;
    const int start = w * chunk;
    const int end = start + chunk < total ? start + chunk : total;
    __global float *gtab = (w == 0) ? grads + offset : scratch + (size_t)(w - 1) * (size_t)n_table;
    for (int base = start; base < end; base += VEC) {
        int live[VEC];
        #pragma unroll
        for (int i = 0; i < VEC; ++i) {
            int g = base + i;
            live[i] = g < end && ((!has_valid) || valid[g < total ? g : 0] != 0);
        }
        backward_block(gtab, points, d_inputs, stride, col, n_points, base, total, live, 0);
    }
}

/* grads[offset + i] += sum_c scratch[c*n_table + i], a contiguous chunk per work-item. */
__kernel void reduce_copies(__global float *grads, const int offset,
                            const __global float *scratch, const int n_table,
                            const int n_copies, const int chunk)
{
    const int w = (int)get_global_id(0);
    const int start = w * chunk;
    const int end = start + chunk < n_table ? start + chunk : n_table;
    for (int i = start; i < end; ++i) {
        float s = grads[offset + i];
        for (int c = 0; c < n_copies; ++c) s += scratch[(size_t)c * (size_t)n_table + i];
        grads[offset + i] = s;
    }
}

/* inputs[n*stride + col + k] = valid[n*n_flags + k] ? 1 : 0 (window validity columns). */
__kernel void write_flags(const __global uchar *valid, const int n_flags,
                          __global float *inputs, const int stride, const int col,
                          const int n_samples)
{
    const int gid = (int)get_global_id(0);
    if (gid >= n_samples * n_flags) return;
    const int n = gid / n_flags;
    const int k = gid - n * n_flags;
    inputs[(size_t)n * (size_t)stride + (size_t)col + k] = valid[gid] ? 1.0f : 0.0f;
}

/* Window midpoints (FieldConfig.midpoints): out (N, P + P/2, 3) = the P given points of each
 * sample, then the midpoint 0.5f * (p[2s] + p[2s+1]) of each consecutive pair s (a window's
 * segment: entry, exit); out_valid likewise, a midpoint valid when both ends are (has_valid
 * = 0: valid / out_valid unused).  One work-item per output point.  Twin:
 * nif_cl.reference.encoding.window_midpoints (bit for bit: one add, one exact halving). */
__kernel void window_midpoints(const __global float *points, const __global uchar *valid,
                               const int has_valid, const int n_samples, const int n_points,
                               __global float *out, __global uchar *out_valid)
{
    const int n_out = n_points + n_points / 2;
    const int gid = (int)get_global_id(0);
    if (gid >= n_samples * n_out) return;
    const int n = gid / n_out;
    const int j = gid - n * n_out;
    const size_t src = (size_t)n * (size_t)n_points;
    __global float *o = out + 3 * (size_t)gid;
    if (j < n_points) {
        const __global float *p = points + 3 * (src + (size_t)j);
        o[0] = p[0]; o[1] = p[1]; o[2] = p[2];
        if (has_valid) out_valid[gid] = valid[src + (size_t)j];
    } else {
        const size_t s = 2 * (size_t)(j - n_points);
        const __global float *a = points + 3 * (src + s);
        const __global float *b = a + 3;
        o[0] = (a[0] + b[0]) * 0.5f;
        o[1] = (a[1] + b[1]) * 0.5f;
        o[2] = (a[2] + b[2]) * 0.5f;
        if (has_valid) out_valid[gid] = (uchar)(valid[src + s] && valid[src + s + 1]);
    }
}
