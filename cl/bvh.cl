/* Linear BVH (LBVH) over N axis-aligned boxes: Morton codes, Karras (2012) hierarchy,
 * bottom-up bounds with atomic visit counters (also the refit), and a ray/box query that
 * exercises the reusable traversal header.  OpenCL C 1.2, no extensions; builds bare.
 *
 * =========================================================================================
 * Device buffers (the contract with bvh_traverse.h, trace.cl and the voxel traversal)
 * =========================================================================================
 * Input boxes     lowers, uppers: float[3N] (row i = box of primitive i), lower <= upper.
 * Morton codes    codes: uint[N], per primitive (30 bits, see bvh_morton).
 * Sorted order    sorted_codes: uint[N] ascending; order: int[N], order[j] = primitive of
 *                 Morton rank j (ties broken by primitive index: the sort is stable over
 *                 primitive order).
 * Nodes           nodes: float4[2*(2N-1)]; node k = (nodes[2k], nodes[2k+1]) =
 *                 ((lower.xyz, as_float(a)), (upper.xyz, as_float(b))):
 *                   internal node k in [0, N-2]: a = left child, b = right child (node ids)
 *                   leaf node     k in [N-1, 2N-2]: a = order[k-(N-1)] (primitive index),
 *                                                  b = -1 (BVH_LEAF_TAG)
 *                 Root = node 0 (it is the only leaf when N == 1).
 * Children        children: int2[N-1] (the same a, b as in the node records).
 * Parents         parents: int[2N-1], parents[0] = -1.
 * Visit counters  flags: uint[N-1] (parity counters, see bvh_bounds).
 *
 * Karras hierarchy: internal node i covers a contiguous range of sorted leaves with one end
 * at i; its split gamma is the highest position where the augmented keys
 * (code << 32 | rank) differ, so duplicate codes are split by rank.  Children: the left
 * range [first, gamma] is leaf gamma if first == gamma else internal node gamma; the right
 * range [gamma+1, last] is leaf gamma+1 if last == gamma+1 else internal node gamma+1.
 * A leaf with Morton rank j is node N-1+j.
 */
#pragma OPENCL FP_CONTRACT OFF

/* the shared part only (BVH_INTERSECT_PRIM not defined yet): BVH_STACK_SIZE, BVH_LEAF_TAG,
 * the box test; and through it cl/common.h */
#include "bvh_traverse.h"

/* selects, not fabs/fmin/fmax (NIF_ABS, NIF_MIN3, NIF_MAX3 of cl/common.h): PoCL 3.0 does
 * not inline those builtins (README, "Measurements behind design choices").  Exact for finite
 * values; NaN boxes are rejected before. */
#define LB_BOX_OK(lo, hi) ((lo.x <= hi.x) && (lo.y <= hi.y) && (lo.z <= hi.z) \
    && (NIF_ABS(lo.x) <= 1e30f) && (NIF_ABS(lo.y) <= 1e30f) && (NIF_ABS(lo.z) <= 1e30f) \
    && (NIF_ABS(hi.x) <= 1e30f) && (NIF_ABS(hi.y) <= 1e30f) && (NIF_ABS(hi.z) <= 1e30f))

/* ------------------------------------------------------------------ scene bounds */

/* Partial reduction: work-item g covers primitives [g*chunk, min(n, (g+1)*chunk)).
 * Writes per work-item: smin.xyz (min of lower+upper, i.e. twice the centroid), smax.xyz,
 * the number of bad boxes (a non-finite coordinate, or lower > upper, or |x| > 1e30) and
 * the first bad index (or n).  Launch at least ceil(n/chunk) work-items; the extra ones
 * write nothing.  partial layout: float[8*G] = (smin.xyz, 0, smax.xyz, 0),
 * stats: int[2*G] = (bad count, first bad). */
__kernel void bvh_centroid_bounds(__global const float *lowers, __global const float *uppers,
                                  const int n, const int chunk,
                                  __global float *partial, __global int *stats)
{
    const int g = get_global_id(0);
    const int begin = g * chunk;
    if (begin >= n) return;                      /* padding work-items (g >= groups) */
    int end = begin + chunk;
    if (end > n) end = n;
    float3 smin = (float3)(INFINITY), smax = (float3)(-INFINITY);
    int bad = 0, first_bad = n;
    for (int i = begin; i < end; ++i) {
        const float3 lo = vload3(i, lowers);
        const float3 hi = vload3(i, uppers);
        /* NaN fails every comparison, so !(a <= b) also catches it */
        const int ok = LB_BOX_OK(lo, hi);
        if (!ok) {
            if (bad == 0) first_bad = i;
            ++bad;
            continue;
        }
        const float3 s = lo + hi;
        smin = NIF_MIN3(smin, s);
        smax = NIF_MAX3(smax, s);
    }
    vstore4((float4)(smin, 0.0f), 2 * g, partial);
    vstore4((float4)(smax, 0.0f), 2 * g + 1, partial);
    stats[2 * g] = bad;
    stats[2 * g + 1] = first_bad;
}

/* ------------------------------------------------------------------ Morton codes */

/* The 10 low bits of v spread to every third bit. */
inline uint bvh_expand10(uint v)
{
    v &= 0x3ffu;
    v = (v | (v << 16)) & 0x030000FFu;
    v = (v | (v << 8)) & 0x0300F00Fu;
    v = (v | (v << 4)) & 0x030C30C3u;
    v = (v | (v << 2)) & 0x09249249u;
    return v;
}

inline uint bvh_quantize(const float s, const float smin, const float scale)
{
    const float q = (s - smin) * scale;          /* >= 0; one rounded sub, one rounded mul */
    uint u = (uint)q;                            /* truncation toward zero */
    return u > 1023u ? 1023u : u;
}

/* 30-bit Morton code of each box's centroid.  Everything is float32 with correctly rounded
 * +, -, * only (no division, contraction off), so the host twin reproduces it bit for bit:
 *   s = lower + upper (twice the centroid), q = (s - smin) * scale, scale = 1024/(smax-smin)
 *   computed on the host in float32 (0 on a flat axis), cell = min(trunc(q), 1023),
 *   code = expand(cx) << 2 | expand(cy) << 1 | expand(cz)   (x most significant). */
__kernel void bvh_morton(__global const float *lowers, __global const float *uppers,
                         const int n, const float4 smin, const float4 scale,
                         __global uint *codes)
{
    const int i = get_global_id(0);
    if (i >= n) return;
    const float3 s = vload3(i, lowers) + vload3(i, uppers);
    const uint cx = bvh_quantize(s.x, smin.x, scale.x);
    const uint cy = bvh_quantize(s.y, smin.y, scale.y);
    const uint cz = bvh_quantize(s.z, smin.z, scale.z);
    codes[i] = (bvh_expand10(cx) << 2) | (bvh_expand10(cy) << 1) | bvh_expand10(cz);
}

/* ------------------------------------------------------------------ Karras hierarchy */

/* Common-prefix length of the augmented keys (code << 32 | rank) of ranks i and j;
 * -1 when j is out of range. */
inline int bvh_delta(__global const uint *codes, const int n, const int i, const int j)
{
    if (j < 0 || j >= n) return -1;
    const uint a = codes[i], b = codes[j];
    if (a != b) return (int)clz(a ^ b);
    return 32 + (int)clz((uint)(i ^ j));
}

/* One work-item per rank i in [0, n): internal node i (i < n-1) gets its children, the
 * children their parent, and the node's visit counter is zeroed. */
__kernel void bvh_hierarchy(__global const uint *sorted_codes, const int n,
                            __global int2 *children, __global int *parents,
                            __global uint *flags)
{
    const int i = get_global_id(0);
    if (i >= n - 1) {
        if (i == n - 1 && n == 1) parents[0] = -1;
        return;
    }
    if (i == 0) parents[0] = -1;
    const int d = (bvh_delta(sorted_codes, n, i, i + 1) - bvh_delta(sorted_codes, n, i, i - 1)) >= 0 ? 1 : -1;
    const int dmin = bvh_delta(sorted_codes, n, i, i - d);
    int lmax = 2;
    while (bvh_delta(sorted_codes, n, i, i + lmax * d) > dmin) lmax <<= 1;
    int l = 0;
    for (int t = lmax >> 1; t >= 1; t >>= 1)
        if (bvh_delta(sorted_codes, n, i, i + (l + t) * d) > dmin) l += t;
    const int j = i + l * d;
    const int dnode = bvh_delta(sorted_codes, n, i, j);
    int s = 0;
    int t = l;
    do {
        t = (t + 1) >> 1;                       /* ceil(l/2), ceil(l/4), ..., 1 */
        if (bvh_delta(sorted_codes, n, i, i + (s + t) * d) > dnode) s += t;
    } while (t > 1);
    const int gamma = i + s * d + (d < 0 ? -1 : 0);
    const int first = i < j ? i : j;
    const int last = i < j ? j : i;
    const int left = (first == gamma) ? (n - 1) + gamma : gamma;
    const int right = (last == gamma + 1) ? (n - 1) + gamma + 1 : gamma + 1;
    children[i] = (int2)(left, right);
    parents[left] = i;
    parents[right] = i;
    flags[i] = 0u;
}

/* ------------------------------------------------------------------ bottom-up bounds */

/* Leaf boxes from the primitives' boxes, then internal boxes bottom-up (build and refit).
 * One work-item per leaf (Morton rank j).  After writing its node, a work-item publishes it
 * (mem_fence) and increments the parent's visit counter with atomic_inc; the counters are
 * parity counters: each refit increments every counter exactly twice, so the first arrival
 * sees an even value and stops, the second sees an odd value, fences, reads both children
 * (volatile loads: the sibling was written by another work-item, possibly in another work-
 * group, so the read must not be served from a stale cache) and writes the parent's box,
 * then climbs.  No reset between refits is needed; bvh_hierarchy zeroes the counters.
 * bad[0] counts leaves whose box has a NaN, |x| > 1e30 or lower > upper (the host reads it
 * when it could not validate the input itself). */
__kernel void bvh_bounds(__global const float *lowers, __global const float *uppers,
                         const int n, __global const int *order,
                         __global const int2 *children, __global const int *parents,
                         volatile __global uint *flags, __global float4 *nodes,
                         volatile __global uint *bad)
{
    const int j = get_global_id(0);
    if (j >= n) return;
    const int prim = order[j];
    const float3 lo = vload3(prim, lowers);
    const float3 hi = vload3(prim, uppers);
    /* comparisons only (NaN fails them); same rule as bvh_centroid_bounds */
    if (!LB_BOX_OK(lo, hi)) atomic_inc(bad);
    int node = (n - 1) + j;
    nodes[2 * node] = (float4)(lo, as_float(prim));
    nodes[2 * node + 1] = (float4)(hi, as_float(BVH_LEAF_TAG));
    while (node != 0) {
        const int p = parents[node];
        mem_fence(CLK_GLOBAL_MEM_FENCE);           /* our node's box before the counter */
        const uint old = atomic_inc(&flags[p]);
        if ((old & 1u) == 0u) return;              /* first arrival: the sibling goes on */
        mem_fence(CLK_GLOBAL_MEM_FENCE);           /* the counter before the sibling's box */
        const int2 c = children[p];
        volatile __global const float4 *vn = (volatile __global const float4 *)nodes;
        const float4 alo = vn[2 * c.x], ahi = vn[2 * c.x + 1];
        const float4 blo = vn[2 * c.y], bhi = vn[2 * c.y + 1];
        /* min/max of float32 values are exact, so the parent box is the exact union */
        const float3 alo3 = alo.xyz, blo3 = blo.xyz, ahi3 = ahi.xyz, bhi3 = bhi.xyz;
        const float3 plo = NIF_MIN3(alo3, blo3);
        const float3 phi = NIF_MAX3(ahi3, bhi3);
        nodes[2 * p] = (float4)(plo, as_float(c.x));
        nodes[2 * p + 1] = (float4)(phi, as_float(c.y));
        node = p;
    }
}

/* ------------------------------------------------------------------ ray/box queries */

/* Primitive test for the box query: the primitive's own box (the leaf box).  A hit is the
 * overlap of the box's [t_near, t_far] with (tmin, tmax); its t is max(t_near, tmin) (the
 * ray enters the box there, or starts inside it), accepted when < tmax.  Same conservative
 * slab test (and per-ray constants) as the traversal (bvh_box_ray, bvh_box_hit: from the
 * shared part of bvh_traverse.h, included at the top). */
typedef struct { BvhBoxRay br; } BoxRay;
typedef struct { int prim; } BoxHit;

inline float bvh_box_prim(__global const float4 *nodes, const int leaf, const int num_prims,
                          const int prim, const BoxRay *r, const float tmin, const float tmax,
                          BoxHit *hit);

#define BVH_PAYLOAD_T BoxRay
#define BVH_HIT_T BoxHit
#define BVH_INTERSECT_PRIM(prim, leaf, tmin, tmax, payload, hit) \
    bvh_box_prim(nodes, leaf, num_prims, prim, payload, tmin, tmax, hit)
#define BVH_CLOSEST_FN bvh_closest_box
#define BVH_ANY_FN bvh_any_box
#include "bvh_traverse.h"

inline float bvh_box_prim(__global const float4 *nodes, const int leaf, const int num_prims,
                          const int prim, const BoxRay *r, const float tmin, const float tmax,
                          BoxHit *hit)
{
    const int k = (num_prims - 1) + leaf;
    float t;
    if (!bvh_box_hit(nodes[2 * k], nodes[2 * k + 1], &r->br, tmin, tmax, &t))
        return INFINITY;
    if (!(t < tmax)) return INFINITY;
    hit->prim = prim;
    return t;
}

/* Closest box hit per ray: out_t (INFINITY on a miss), out_prim (-1).  tmin/tmax are read
 * at index i*stride (stride 0: one value for all rays).  status[0] counts rays whose
 * traversal stack overflowed. */
__kernel void bvh_query_closest(__global const float4 *nodes, const int num_prims,
                                __global const float *origins, __global const float *dirs,
                                __global const float *tmins, const int tmin_stride,
                                __global const float *tmaxs, const int tmax_stride,
                                const int nrays, __global float *out_t, __global int *out_prim,
                                volatile __global uint *status)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const float3 o = vload3(i, origins);
    const float3 d = vload3(i, dirs);
    BoxRay r;
    r.br = bvh_box_ray(o, d, nodes[0], nodes[1]);   /* nodes has >= 2 float4 even if empty */
    BoxHit h;
    h.prim = -1;
    int st = 0;
    const float t = bvh_closest_box(nodes, num_prims, o, d, tmins[i * tmin_stride],
                                    tmaxs[i * tmax_stride], &r, &h, &st);
    if (st) atomic_inc(status);
    out_t[i] = t;
    out_prim[i] = (t < INFINITY) ? h.prim : -1;
}

/* Any box hit per ray (1/0 in out_hit). */
__kernel void bvh_query_any(__global const float4 *nodes, const int num_prims,
                            __global const float *origins, __global const float *dirs,
                            __global const float *tmins, const int tmin_stride,
                            __global const float *tmaxs, const int tmax_stride,
                            const int nrays, __global uchar *out_hit,
                            volatile __global uint *status)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const float3 o = vload3(i, origins);
    const float3 d = vload3(i, dirs);
    BoxRay r;
    r.br = bvh_box_ray(o, d, nodes[0], nodes[1]);   /* nodes has >= 2 float4 even if empty */
    BoxHit h;
    h.prim = -1;
    int st = 0;
    const int hit = bvh_any_box(nodes, num_prims, o, d, tmins[i * tmin_stride],
                                tmaxs[i * tmax_stride], &r, &h, &st);
    if (st) atomic_inc(status);
    out_hit[i] = (uchar)(hit ? 1 : 0);
}
