/* Stack-based closest-hit and any-hit traversal of the nif_cl linear BVH (built by bvh.cl),
 * for kernels that #include this header with their own primitive test.
 * OpenCL C 1.2, no extensions.
 *
 * ---------------------------------------------------------------------------------------
 * Node layout (the contract with cl/bvh.cl; see the top of that file for the full story)
 * ---------------------------------------------------------------------------------------
 * One buffer `__global const float4 *nodes` of 2*(2N-1) float4 for N >= 1 primitives.
 * Node k occupies nodes[2k] = (lower.xyz, a) and nodes[2k+1] = (upper.xyz, b), where a and
 * b are int bit patterns (as_int):
 *   internal node (k <  N-1): a = left child node index, b = right child node index (>= 0)
 *   leaf          (k >= N-1): a = primitive index,       b = -1 (BVH_LEAF_TAG)
 * The root is node 0 (a leaf when N == 1).  Leaf k holds the primitive of Morton rank
 * k-(N-1) ("leaf index").  N == 0: pass num_prims = 0 and any (dummy) buffer: every query
 * misses without reading it.
 *
 * ---------------------------------------------------------------------------------------
 * Protocol for the including file
 * ---------------------------------------------------------------------------------------
 * Before `#include "bvh_traverse.h"` define:
 *
 *   BVH_PAYLOAD_T   a type holding whatever per-ray data the primitive test needs
 *                   (e.g. precomputed shear constants); passed by const private pointer.
 *   BVH_HIT_T       the hit-record type the primitive test fills in.
 *   BVH_INTERSECT_PRIM(prim, leaf, tmin, tmax, payload, hit)
 *                   an expression of type float, evaluated inside the traversal function.
 *                   `prim` (int) is the primitive index stored in the leaf, `leaf` (int)
 *                   its Morton rank in [0, N), `tmin`/`tmax` (float) the open interval
 *                   still searched, `payload` (const BVH_PAYLOAD_T *) and `hit`
 *                   (BVH_HIT_T *).  It must return the distance t of the first hit of
 *                   primitive `prim` with tmin < t < tmax and then (only then) update
 *                   *hit; otherwise return a value that is not < tmax (INFINITY) and leave
 *                   *hit untouched.  It may use the traversal function's extra parameters
 *                   (BVH_EXTRA_PARAMS) by name.
 * and optionally:
 *   BVH_EXTRA_PARAMS  extra parameters appended to the traversal functions' parameter
 *                   list, WITH a leading comma, e.g. `, __global const float4 *tris`
 *                   (default: none).  Callers pass the matching arguments last.
 *   BVH_CLOSEST_FN  name of the generated closest-hit function (default bvh_closest_hit)
 *   BVH_ANY_FN      name of the generated any-hit function     (default bvh_any_hit)
 *   BVH_STACK_SIZE  traversal stack entries (default 64; see below).  Fixed per
 *                   translation unit: it must be defined before the FIRST include.
 *
 * The header generates
 *
 *   float BVH_CLOSEST_FN(__global const float4 *nodes, int num_prims,
 *                        float3 org, float3 dir, float tmin, float tmax,
 *                        const BVH_PAYLOAD_T *payload, BVH_HIT_T *hit, int *status
 *                        BVH_EXTRA_PARAMS)
 *       -> t of the closest hit with tmin < t < tmax (*hit holds that hit's record),
 *          or INFINITY on a miss (*hit untouched).
 *   int   BVH_ANY_FN(... same parameters ...)
 *       -> 1 as soon as any primitive reports a hit in (tmin, tmax), else 0.
 *
 * Leaf children are tested as soon as their box is hit (no extra loop iteration).  A kernel
 * that wants the slab test itself (e.g. a box primitive) builds the same per-ray constants
 * with bvh_box_ray(org, dir, nodes[0], nodes[1]) and calls bvh_box_hit.
 *
 * `*status` is OR-ed with BVH_STATUS_OVERFLOW when the stack was full and a subtree had to
 * be dropped: the answer for that ray is then unreliable and the caller must report it
 * (never write out of bounds; the kernels in nif_cl count such rays and the host raises).
 * With the builder in bvh.cl the stack cannot overflow at the default size: Karras trees
 * over 30-bit Morton codes augmented by a 32-bit rank have strictly increasing common-
 * prefix lengths (2..63) down every path, so at most 62 internal levels, and ordered
 * traversal keeps at most one entry per level.
 *
 * Including the header while BVH_INTERSECT_PRIM is undefined provides only the shared part
 * (BvhBoxRay, bvh_box_ray, bvh_box_hit, bvh_safe_inv_dir, the node accessors and constants),
 * e.g. to declare a payload type that embeds a BvhBoxRay; include it again with the
 * protocol macros to get the traversal functions.
 *
 * The header undefines BVH_INTERSECT_PRIM, BVH_PAYLOAD_T, BVH_HIT_T, BVH_EXTRA_PARAMS,
 * BVH_CLOSEST_FN and BVH_ANY_FN at its end, so it can be included again with another
 * primitive test (and other function names) in the same file.
 *
 * ---------------------------------------------------------------------------------------
 * Robust, conservative box test (choices made here)
 * ---------------------------------------------------------------------------------------
 * - Zero (or |d| < BVH_DIR_EPS) direction components are replaced by +-BVH_DIR_EPS before
 *   inverting, with the sign of the component (so -0 stays negative): the inverse is finite
 *   and (plane - origin) * inverse never forms 0*inf, so axis-parallel rays produce no NaN
 *   and a ray lying exactly in a slab plane counts as inside that (closed) slab.
 * - Every box is enlarged, on every side, by e = BVH_BOX_REL_EPS * (largest |coordinate| of
 *   the root box + largest |origin coordinate|), a per-ray bound of BVH_BOX_REL_EPS times
 *   |corner - origin| over all boxes of the tree (2^-19, i.e. 32 float32 ulp, relative).
 *   It covers the float32 rounding of the slab arithmetic (the inverse direction, the
 *   subtraction and the product: under 4 ulp relative) AND the rounding of a ray-space
 *   (translate + shear) primitive test such as the watertight triangle test in trace.cl,
 *   whose computed picture is the exact one with vertices moved by a few ulp of
 *   |vertex - origin|.  Without it a ray through a shared edge or vertex that the rounded test
 *   assigns to the neighbouring triangle could cull that triangle's box and slip through a
 *   closed mesh (Woop, Benthin, Wald 2013: traversal must be conservative too).  The
 *   enlargement only adds box visits, never changes a primitive's answer.  (This per-ray
 *   form together with testing leaf children in place is faster on PoCL than a per-box
 *   bound, max |corner - origin| of each box, computed in every box test.)
 * - A box is entered when [t_near, t_far] overlaps the searched interval (closed test on the
 *   enlarged box: conservative).  Children are visited nearest entry first; a popped entry
 *   is skipped only when its entry t is strictly beyond the best hit so far.
 */
#ifndef NIF_CL_BVH_TRAVERSE_COMMON_H
#define NIF_CL_BVH_TRAVERSE_COMMON_H

#include "common.h"

#ifndef BVH_STACK_SIZE
#define BVH_STACK_SIZE 64
#endif
#if BVH_STACK_SIZE < 1
#error "BVH_STACK_SIZE must be at least 1"
#endif

#define BVH_LEAF_TAG (-1)
#define BVH_STATUS_OVERFLOW 1

#ifndef BVH_DIR_EPS
#define BVH_DIR_EPS 1e-35f
#endif
#ifndef BVH_BOX_REL_EPS
#define BVH_BOX_REL_EPS 1.9073486328125e-06f /* 2^-19: 32 float32 ulp */
#endif

/* Plain selects instead of the fabs/fmin/fmax/copysign builtins: PoCL 3.0 does not inline
 * those (README, "Measurements behind design choices").  NIF_ABS, NIF_MIN,
 * NIF_MAX: cl/common.h.  Arguments are evaluated more than once: pass plain values. */

/* Finite, sign-preserving inverse of a direction (see "Robust box test" above). */
inline float bvh_safe_inv1(const float d)
{
    /* signbit via the bit pattern keeps -0.0 negative */
    const float safe = (as_int(d) < 0) ? -BVH_DIR_EPS : BVH_DIR_EPS;
    return 1.0f / (NIF_ABS(d) >= BVH_DIR_EPS ? d : safe);
}

inline float3 bvh_safe_inv_dir(const float3 d)
{
    return (float3)(bvh_safe_inv1(d.x), bvh_safe_inv1(d.y), bvh_safe_inv1(d.z));
}

/* Per-ray constants of the conservative slab test: the origin shifted by -e and +e, where
 * e = BVH_BOX_REL_EPS * (largest |coordinate| of the root box + largest |origin coordinate|)
 * bounds BVH_BOX_REL_EPS * |corner - origin| for every box of the tree. */
typedef struct { float3 org_lo, org_hi, inv; } BvhBoxRay;

inline BvhBoxRay bvh_box_ray(const float3 org, const float3 dir, const float4 root_lo, const float4 root_hi)
{
    const float sx = NIF_MAX(NIF_ABS(root_lo.x), NIF_ABS(root_hi.x));
    const float sy = NIF_MAX(NIF_ABS(root_lo.y), NIF_ABS(root_hi.y));
    const float sz = NIF_MAX(NIF_ABS(root_lo.z), NIF_ABS(root_hi.z));
    const float s = NIF_MAX(NIF_MAX(sx, sy), sz);
    const float ox = NIF_ABS(org.x), oy = NIF_ABS(org.y), oz = NIF_ABS(org.z);
    const float so = NIF_MAX(NIF_MAX(ox, oy), oz);
    const float e = (s + so) * BVH_BOX_REL_EPS;
    BvhBoxRay r;
    r.org_lo = org + (float3)(e);     /* lo - (o + e) = (lo - e) - o */
    r.org_hi = org - (float3)(e);     /* hi - (o - e) = (hi + e) - o */
    r.inv = bvh_safe_inv_dir(dir);
    return r;
}

/* Conservative slab test of the box [lo.xyz, hi.xyz] against the interval (tmin, tmax).
 * Returns 1 and the (conservative) entry distance max(t_near, tmin) when they overlap. */
inline int bvh_box_hit(const float4 lo, const float4 hi, const BvhBoxRay *r,
                       const float tmin, const float tmax, float *t_enter)
{
    const float ax = (lo.x - r->org_lo.x) * r->inv.x, bx = (hi.x - r->org_hi.x) * r->inv.x;
    const float ay = (lo.y - r->org_lo.y) * r->inv.y, by = (hi.y - r->org_hi.y) * r->inv.y;
    const float az = (lo.z - r->org_lo.z) * r->inv.z, bz = (hi.z - r->org_hi.z) * r->inv.z;
    float tn = NIF_MAX(NIF_MAX(NIF_MIN(ax, bx), NIF_MIN(ay, by)), NIF_MIN(az, bz));
    float tf = NIF_MIN(NIF_MIN(NIF_MAX(ax, bx), NIF_MAX(ay, by)), NIF_MAX(az, bz));
    tn = NIF_MAX(tn, tmin);
    tf = NIF_MIN(tf, tmax);
    *t_enter = tn;
    return tn <= tf;
}

inline float4 bvh_node_lo(__global const float4 *nodes, const int k) { return nodes[2 * k]; }
inline float4 bvh_node_hi(__global const float4 *nodes, const int k) { return nodes[2 * k + 1]; }

#endif /* NIF_CL_BVH_TRAVERSE_COMMON_H */

/* ------------------------------------------------------------ re-includable part */

#ifdef BVH_INTERSECT_PRIM   /* without it: only the shared helpers above */
#ifndef BVH_PAYLOAD_T
#error "define BVH_PAYLOAD_T (per-ray data type for the primitive test) before including bvh_traverse.h"
#endif
#ifndef BVH_HIT_T
#error "define BVH_HIT_T (hit record type) before including bvh_traverse.h"
#endif
#ifndef BVH_EXTRA_PARAMS
#define BVH_EXTRA_PARAMS
#endif
#ifndef BVH_CLOSEST_FN
#define BVH_CLOSEST_FN bvh_closest_hit
#endif
#ifndef BVH_ANY_FN
#define BVH_ANY_FN bvh_any_hit
#endif

inline float BVH_CLOSEST_FN(__global const float4 *nodes, const int num_prims,
                            const float3 org, const float3 dir,
                            const float tmin, const float tmax,
                            const BVH_PAYLOAD_T *payload, BVH_HIT_T *hit, int *status
                            BVH_EXTRA_PARAMS)
{
    if (num_prims <= 0) return INFINITY;
    const int first_leaf = num_prims - 1;
    const float4 root_lo = bvh_node_lo(nodes, 0), root_hi = bvh_node_hi(nodes, 0);
    const BvhBoxRay br = bvh_box_ray(org, dir, root_lo, root_hi);
    float t_best = INFINITY;
    float t_cut = tmax;   /* upper end of the open interval still searched */
    float t_enter;
    if (!bvh_box_hit(root_lo, root_hi, &br, tmin, t_cut, &t_enter)) return INFINITY;
    if (first_leaf == 0) {
        const float t = BVH_INTERSECT_PRIM(as_int(root_lo.w), 0, tmin, t_cut, payload, hit);
        return t < t_cut ? t : INFINITY;
    }
    int stack_node[BVH_STACK_SIZE];
    float stack_t[BVH_STACK_SIZE];
    int sp = 0;
    int node = 0;             /* always an internal node */
    for (;;) {
        const int a = as_int(bvh_node_lo(nodes, node).w);
        const int b = as_int(bvh_node_hi(nodes, node).w);
        const float4 alo = bvh_node_lo(nodes, a), ahi = bvh_node_hi(nodes, a);
        const float4 blo = bvh_node_lo(nodes, b), bhi = bvh_node_hi(nodes, b);
        float ta, tb;
        int ha = bvh_box_hit(alo, ahi, &br, tmin, t_cut, &ta);
        int hb = bvh_box_hit(blo, bhi, &br, tmin, t_cut, &tb);
        /* leaf children: test the primitive now */
        if (ha && a >= first_leaf) {
            const float t = BVH_INTERSECT_PRIM(as_int(alo.w), a - first_leaf, tmin, t_cut, payload, hit);
            if (t < t_cut) { t_cut = t; t_best = t; }
            ha = 0;
        }
        if (hb && b >= first_leaf) {
            const float t = BVH_INTERSECT_PRIM(as_int(blo.w), b - first_leaf, tmin, t_cut, payload, hit);
            if (t < t_cut) { t_cut = t; t_best = t; }
            hb = 0;
        }
        int next = -1;
        if (ha && hb) {
            const int a_first = ta <= tb;
            next = a_first ? a : b;
            if (sp < BVH_STACK_SIZE) {
                stack_node[sp] = a_first ? b : a;
                stack_t[sp] = a_first ? tb : ta;
                ++sp;
            } else {
                *status |= BVH_STATUS_OVERFLOW;   /* far subtree dropped: flagged */
            }
        } else if (ha) {
            next = a;
        } else if (hb) {
            next = b;
        }
        while (next < 0 && sp > 0) {
            --sp;
            if (stack_t[sp] <= t_cut) next = stack_node[sp];
        }
        if (next < 0) break;
        node = next;
    }
    return t_best;
}

inline int BVH_ANY_FN(__global const float4 *nodes, const int num_prims,
                      const float3 org, const float3 dir,
                      const float tmin, const float tmax,
                      const BVH_PAYLOAD_T *payload, BVH_HIT_T *hit, int *status
                      BVH_EXTRA_PARAMS)
{
    if (num_prims <= 0) return 0;
    const int first_leaf = num_prims - 1;
    const float4 root_lo = bvh_node_lo(nodes, 0), root_hi = bvh_node_hi(nodes, 0);
    const BvhBoxRay br = bvh_box_ray(org, dir, root_lo, root_hi);
    float t_enter;
    if (!bvh_box_hit(root_lo, root_hi, &br, tmin, tmax, &t_enter)) return 0;
    if (first_leaf == 0)
        return BVH_INTERSECT_PRIM(as_int(root_lo.w), 0, tmin, tmax, payload, hit) < tmax;
    int stack_node[BVH_STACK_SIZE];
    int sp = 0;
    int node = 0;
    for (;;) {
        const int a = as_int(bvh_node_lo(nodes, node).w);
        const int b = as_int(bvh_node_hi(nodes, node).w);
        const float4 alo = bvh_node_lo(nodes, a), ahi = bvh_node_hi(nodes, a);
        const float4 blo = bvh_node_lo(nodes, b), bhi = bvh_node_hi(nodes, b);
        float ta, tb;
        int ha = bvh_box_hit(alo, ahi, &br, tmin, tmax, &ta);
        int hb = bvh_box_hit(blo, bhi, &br, tmin, tmax, &tb);
        if (ha && a >= first_leaf) {
            if (BVH_INTERSECT_PRIM(as_int(alo.w), a - first_leaf, tmin, tmax, payload, hit) < tmax) return 1;
            ha = 0;
        }
        if (hb && b >= first_leaf) {
            if (BVH_INTERSECT_PRIM(as_int(blo.w), b - first_leaf, tmin, tmax, payload, hit) < tmax) return 1;
            hb = 0;
        }
        int next = -1;
        if (ha && hb) {
            next = a;
            if (sp < BVH_STACK_SIZE) stack_node[sp++] = b;
            else *status |= BVH_STATUS_OVERFLOW;
        } else if (ha) {
            next = a;
        } else if (hb) {
            next = b;
        }
        if (next < 0 && sp > 0) next = stack_node[--sp];
        if (next < 0) break;
        node = next;
    }
    return 0;
}

#undef BVH_INTERSECT_PRIM
#undef BVH_PAYLOAD_T
#undef BVH_HIT_T
#undef BVH_EXTRA_PARAMS
#undef BVH_CLOSEST_FN
#undef BVH_ANY_FN

#endif /* BVH_INTERSECT_PRIM */
