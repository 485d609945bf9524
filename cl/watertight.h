/* Watertight ray/triangle test (Woop, Benthin, Wald 2013), shared by cl/trace.cl (the exact
 * tracer) and cl/ground_truth.cl (rest chords against the voxels' triangles); its ray set-up
 * (WtRay, wt_setup) also serves cl/hexahedron.h, whose hex_shear/hex_tris run the same test
 * on a voxel's 12 face triangles at once.
 * OpenCL C 1.2.  The including file sets `#pragma OPENCL FP_CONTRACT OFF` and, where the
 * device has cl_khr_fp64, enables it and defines WT_HAVE_FP64 before the include.
 *
 * The ray is translated to the origin, the axis kz of the largest |d| becomes the ray axis,
 * kx/ky the other two (swapped when d[kz] < 0 so the winding is kept), and the triangle is
 * sheared so the ray runs along +z.  The 2-D edge functions U, V, W of the sheared vertices
 * decide the hit; with FP contraction off, an edge shared by two triangles gets exactly
 * opposite (or equal) values from both, so no ray passes between them.  Zero counts as
 * inside; when an edge function is exactly 0.0f all three are redone in double (exact
 * products of floats) where WT_HAVE_FP64 is defined.  Back faces are not culled.
 *
 * Optionally define WT_INLINE (default `inline`) to force inlining of wt_triangle.
 */
#ifndef NIF_CL_WATERTIGHT_H
#define NIF_CL_WATERTIGHT_H

#include "common.h"   /* NIF_ABS: a select, not fabs (PoCL 3.0 does not inline the builtin) */

#ifndef WT_INLINE
#define WT_INLINE inline
#endif

typedef struct {
    float3 o;
    int kx, ky, kz;
    float sx, sy, sz;
} WtRay;

inline float wt_comp(const float3 a, const int k) { return k == 0 ? a.x : (k == 1 ? a.y : a.z); }

/* Per-ray constants of the test (d need not be unit length; t is then in units of d). */
inline WtRay wt_setup(const float3 o, const float3 d)
{
    WtRay r;
    r.o = o;
    const float ax = NIF_ABS(d.x), ay = NIF_ABS(d.y), az = NIF_ABS(d.z);
    const int kz = (ax >= ay) ? ((ax >= az) ? 0 : 2) : ((ay >= az) ? 1 : 2);
    int kx = kz + 1; if (kx == 3) kx = 0;
    int ky = kx + 1; if (ky == 3) ky = 0;
    const float dz = wt_comp(d, kz);
    if (dz < 0.0f) { const int tmp = kx; kx = ky; ky = tmp; }
    r.kx = kx; r.ky = ky; r.kz = kz;
    r.sx = wt_comp(d, kx) / dz;
    r.sy = wt_comp(d, ky) / dz;
    r.sz = 1.0f / dz;
    return r;
}

/* Ray parameter t of the hit of triangle (A0, B0, C0), INFINITY on a miss (no interval is
 * applied: the caller checks its own), and the barycentrics (weights of A0, B0, C0). */
WT_INLINE float wt_triangle(const WtRay *r, const float3 A0, const float3 B0, const float3 C0,
                            float *bu, float *bv, float *bw)
{
    const float3 A = A0 - r->o, B = B0 - r->o, C = C0 - r->o;
    const float Az0 = wt_comp(A, r->kz), Bz0 = wt_comp(B, r->kz), Cz0 = wt_comp(C, r->kz);
    const float Ax = wt_comp(A, r->kx) - r->sx * Az0;
    const float Ay = wt_comp(A, r->ky) - r->sy * Az0;
    const float Bx = wt_comp(B, r->kx) - r->sx * Bz0;
    const float By = wt_comp(B, r->ky) - r->sy * Bz0;
    const float Cx = wt_comp(C, r->kx) - r->sx * Cz0;
    const float Cy = wt_comp(C, r->ky) - r->sy * Cz0;
    const float U = Cx * By - Cy * Bx;
    const float V = Ax * Cy - Ay * Cx;
    const float W = Bx * Ay - By * Ax;
    const float Az = r->sz * Az0, Bz = r->sz * Bz0, Cz = r->sz * Cz0;
#ifdef WT_HAVE_FP64
    if (U == 0.0f || V == 0.0f || W == 0.0f) {
        const double Ud = (double)Cx * (double)By - (double)Cy * (double)Bx;
        const double Vd = (double)Ax * (double)Cy - (double)Ay * (double)Cx;
        const double Wd = (double)Bx * (double)Ay - (double)By * (double)Ax;
        if ((Ud < 0.0 || Vd < 0.0 || Wd < 0.0) && (Ud > 0.0 || Vd > 0.0 || Wd > 0.0)) return INFINITY;
        const double dd = Ud + Vd + Wd;
        if (dd == 0.0) return INFINITY;
        const double T = Ud * (double)Az + Vd * (double)Bz + Wd * (double)Cz;
        *bu = (float)(Ud / dd); *bv = (float)(Vd / dd); *bw = (float)(Wd / dd);
        return (float)(T / dd);
    }
#endif
    if ((U < 0.0f || V < 0.0f || W < 0.0f) && (U > 0.0f || V > 0.0f || W > 0.0f)) return INFINITY;
    const float det = U + V + W;
    if (det == 0.0f) return INFINITY;
    const float T = U * Az + V * Bz + W * Cz;
    const float inv = 1.0f / det;
    *bu = U * inv; *bv = V * inv; *bw = W * inv;
    return T * inv;
}

#endif
