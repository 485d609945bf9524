/* Exact reference tracer: watertight ray/triangle test (Woop, Benthin, Wald 2013) over the
 * LBVH of cl/bvh.cl, traversed with bvh_traverse.h.  OpenCL C 1.2; builds bare.
 *
 * Buffers
 *   verts   float[3V]          vertex positions (float32)
 *   faces   int[3F]            vertex indices of each triangle
 *   tris    float4[3F]         the triangles' vertices in BVH leaf (Morton) order:
 *                              tris[3j+k] = (vertex k of triangle order[j], 0), written by
 *                              tri_gather, so a leaf's triangle is one contiguous read.
 *   nodes   float4[2(2F-1)]    the BVH (layout at the top of bvh.cl)
 *
 * Hits are accepted for tmin < t < tmax (open interval), so a ray leaving a surface with
 * tmin = 0 does not re-hit it at t = 0.  Barycentrics are the weights of vertices 0, 1, 2.
 *
 * Watertight test: cl/watertight.h (shared with cl/ground_truth.cl).  FP contraction is
 * off (pragma below) so an edge shared by two triangles gets bit-identical edge functions.
 */
#pragma OPENCL FP_CONTRACT OFF

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define WT_HAVE_FP64 1
#endif

#include "common.h"   /* NIF_MIN3/NIF_MAX3: selects, not fmin/fmax (PoCL 3.0 does not inline those) */
#include "watertight.h"

typedef struct {
    float u, v, w;
    int prim;
} TriHit;

/* Watertight test of triangle `leaf` (in leaf order) for the open interval (tmin, tmax). */
inline float tri_intersect(__global const float4 *tris, const int leaf, const int prim,
                           const WtRay *r, const float tmin, const float tmax, TriHit *hit)
{
    float u, v, w;
    const float t = wt_triangle(r, tris[3 * leaf].xyz, tris[3 * leaf + 1].xyz,
                                tris[3 * leaf + 2].xyz, &u, &v, &w);
    if (!(t > tmin && t < tmax)) return INFINITY;
    hit->u = u;
    hit->v = v;
    hit->w = w;
    hit->prim = prim;
    return t;
}

#define BVH_PAYLOAD_T WtRay
#define BVH_HIT_T TriHit
#define BVH_EXTRA_PARAMS , __global const float4 *tris
#define BVH_INTERSECT_PRIM(prim, leaf, tmin, tmax, payload, hit) \
    tri_intersect(tris, leaf, prim, payload, tmin, tmax, hit)
#define BVH_CLOSEST_FN tri_closest_hit
#define BVH_ANY_FN tri_any_hit
#include "bvh_traverse.h"

/* ------------------------------------------------------------------ mesh preparation */

/* Box of each triangle (primitive order) from the float32 vertices: exact min/max. */
__kernel void tri_bounds(__global const float *verts, __global const int *faces, const int nfaces,
                         __global float *lowers, __global float *uppers)
{
    const int f = get_global_id(0);
    if (f >= nfaces) return;
    const int3 ix = vload3(f, faces);
    const float3 a = vload3(ix.x, verts), b = vload3(ix.y, verts), c = vload3(ix.z, verts);
    const float3 ab_lo = NIF_MIN3(a, b), ab_hi = NIF_MAX3(a, b);
    vstore3(NIF_MIN3(ab_lo, c), f, lowers);
    vstore3(NIF_MAX3(ab_hi, c), f, uppers);
}

/* Triangles in leaf order: tris[3j+k] = vertex k of triangle order[j]. */
__kernel void tri_gather(__global const float *verts, __global const int *faces,
                         __global const int *order, const int nfaces, __global float4 *tris)
{
    const int j = get_global_id(0);
    if (j >= nfaces) return;
    const int f = order[j];
    const int3 ix = vload3(f, faces);
    tris[3 * j] = (float4)(vload3(ix.x, verts), 0.0f);
    tris[3 * j + 1] = (float4)(vload3(ix.y, verts), 0.0f);
    tris[3 * j + 2] = (float4)(vload3(ix.z, verts), 0.0f);
}

/* ------------------------------------------------------------------ ray queries */

/* Closest hit: out_t (INFINITY on a miss), out_tri (-1), out_bary[3i..3i+2] (0 on a miss).
 * tmin/tmax at index i*stride (stride 0: one value).  status[0] counts stack overflows. */
__kernel void trace_closest(__global const float4 *nodes, const int num_prims,
                            __global const float4 *tris,
                            __global const float *origins, __global const float *dirs,
                            __global const float *tmins, const int tmin_stride,
                            __global const float *tmaxs, const int tmax_stride,
                            const int nrays, __global float *out_t, __global int *out_tri,
                            __global float *out_bary, volatile __global uint *status)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const float3 o = vload3(i, origins);
    const float3 d = vload3(i, dirs);
    const WtRay r = wt_setup(o, d);
    TriHit h;
    h.u = 0.0f; h.v = 0.0f; h.w = 0.0f; h.prim = -1;
    int st = 0;
    const float t = tri_closest_hit(nodes, num_prims, o, d, tmins[i * tmin_stride],
                                    tmaxs[i * tmax_stride], &r, &h, &st, tris);
    if (st) atomic_inc(status);
    const int hit = t < INFINITY;
    out_t[i] = t;
    out_tri[i] = hit ? h.prim : -1;
    vstore3(hit ? (float3)(h.u, h.v, h.w) : (float3)(0.0f), i, out_bary);
}

/* Any hit in (tmin, tmax): out_hit[i] = 1/0. */
__kernel void trace_any(__global const float4 *nodes, const int num_prims,
                        __global const float4 *tris,
                        __global const float *origins, __global const float *dirs,
                        __global const float *tmins, const int tmin_stride,
                        __global const float *tmaxs, const int tmax_stride,
                        const int nrays, __global uchar *out_hit, volatile __global uint *status)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const float3 o = vload3(i, origins);
    const float3 d = vload3(i, dirs);
    const WtRay r = wt_setup(o, d);
    TriHit h;
    h.u = 0.0f; h.v = 0.0f; h.w = 0.0f; h.prim = -1;
    int st = 0;
    const int hit = tri_any_hit(nodes, num_prims, o, d, tmins[i * tmin_stride],
                                tmaxs[i * tmax_stride], &r, &h, &st, tris);
    if (st) atomic_inc(status);
    out_hit[i] = (uchar)(hit ? 1 : 0);
}
