/* The deformed-voxel (hexahedron) traversal machinery of nif_cl, shared by cl/traverse.cl
 * (Traverser: segments into fixed slots) and cl/query.cl (the query engine: windows of K
 * segments at a time).  OpenCL C 1.2.  Float64 twin and the full statement of the rules:
 * nif_cl/reference/traverse.py (its docstring is the specification; this header implements
 * the same rules in float32).  Buffer layouts: the top of cl/traverse.cl.
 *
 * Parts: the ray (TRay: the ray set-up of the watertight test, WtRay of cl/watertight.h, and
 * the traversal's extras), one voxel's 12 face triangles at once
 * (Hex: hex_shear, hex_tris, hex_groups, hex_interval, hex_pick), rest points on faces and
 * inside voxels (rest_on_face, newton_rest), the BVH query for the first voxel event after a
 * cursor (trav_query), and the per-ray state machine that yields one segment at a time
 * (TState, trav_next).  FP contraction is off so shared edges see bit-identical edge
 * functions from both neighbours.
 */
#ifndef NIF_CL_HEXAHEDRON_H
#define NIF_CL_HEXAHEDRON_H
#pragma OPENCL FP_CONTRACT OFF

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define TRAV_HAVE_FP64 1
#define WT_HAVE_FP64 1         /* watertight.h's contract (only its ray set-up is used here) */
#endif

/* NIF_ABS, NIF_MIN, NIF_MAX, NIF_CLAMP01 (selects, not the builtins), NIF_INLINE (helpers
 * holding float8/float16 values must be inlined: PoCL splits them otherwise), NIF_LD3 and
 * NIF_ST3 (vload3/vstore3 are calls on PoCL 3.0: plain scalar accesses, same values) */
#include "common.h"
#include "watertight.h"        /* WtRay, wt_setup: the ray set-up of the watertight test */

#ifndef TRAV_EPS_REL
#define TRAV_EPS_REL 1e-5f
#endif
#ifndef TRAV_SNAP
#define TRAV_SNAP 8.0f
#endif
#ifndef TRAV_NEWTON_ITERS
#define TRAV_NEWTON_ITERS 8
#endif

#define TRAV_OVERFLOW 1
#define TRAV_GUARD 2
#define TRAV_STACK 8

#define TRAV_ALIGN(n) __attribute__((aligned(n)))

/* vload4 is a call on PoCL 3.0 (not inlined): plain scalar loads instead (same values) */
#define TRAV_LD4I(i, p) ((int4)((p)[4 * (size_t)(i)], (p)[4 * (size_t)(i) + 1], (p)[4 * (size_t)(i) + 2], (p)[4 * (size_t)(i) + 3]))

/* local corners of face triangle j = 2f+t (grid.FACE_QUADS split (q0,q1,q2), (q0,q2,q3)) */
__constant uchar TRAV_LT[36] = {0, 4, 6, 0, 6, 2, 1, 3, 7, 1, 7, 5, 0, 1, 5, 0, 5, 4,
                                2, 6, 7, 2, 7, 3, 0, 2, 3, 0, 3, 1, 4, 5, 7, 4, 7, 6};
/* the same triangle seen from the neighbour across its face */
__constant uchar TRAV_TWIN[12] = {3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8};

typedef struct {
    WtRay wt;          /* origin wt.o and the shear constants kx, ky, kz, sx, sy, sz */
    float3 d;          /* direction */
    float omax;        /* max |o_i|, for the tolerance */
    float tmax;        /* the ray's tmax (query events beyond it are not events) */
} TRay;

inline TRay trav_setup(const float3 o, const float3 d, const float tmax)
{
    TRay r;
    r.wt = wt_setup(o, d);
    r.d = d;
    r.omax = NIF_MAX(NIF_MAX(NIF_ABS(o.x), NIF_ABS(o.y)), NIF_ABS(o.z));
    r.tmax = tmax;
    return r;
}

inline float trav_eps(const TRay *r, const float t) { return TRAV_EPS_REL * (1.0f + r->omax + NIF_ABS(t)); }

/* ------------------------------------------------------------------ one voxel */

typedef struct {
    float3 P[8];               /* deformed corners */
    /* sheared corners, and per face triangle (lanes 12..15 unused): hit t (INFINITY: no hit),
     * unnormalized barycentrics of vertices 0,1,2, det (> 0 entering, < 0 leaving); aligned
     * so that hex_shear/hex_tris store them as float8/float16 vectors */
    float X[8] TRAV_ALIGN(32), Y[8] TRAV_ALIGN(32), Z[8] TRAV_ALIGN(32);
    float t[16] TRAV_ALIGN(64);
    float U[16] TRAV_ALIGN(64), V[16] TRAV_ALIGN(64), W[16] TRAV_ALIGN(64);
    float det[16] TRAV_ALIGN(64);
    int gid[12];               /* hit group of each triangle, -1: no hit */
    int ng;                    /* number of groups */
    float g_t0[12], g_t1[12];  /* first / last t of a group */
    uchar g_ent[12], g_lea[12];
    uchar after[12];           /* inside (1) / outside (0) after the group */
} Hex;

inline void hex_load(Hex *h, __global const float *corners, const int v)
{
    __global const float *p = corners + (size_t)v * 24;
#pragma unroll
    for (int c = 0; c < 8; ++c) h->P[c] = NIF_LD3(c, p);
}

/* The 8 corners in ray space (Woop et al.): X, Y across the ray, Z along it (float8 over the
 * corners; the same arithmetic per corner as the scalar form q = P - o, X = q_kx - Sx q_kz,
 * Y = q_ky - Sy q_kz, Z = Sz q_kz). */
NIF_INLINE void hex_shear(Hex *h, const WtRay *r)
{
    const float8 px = (float8)(h->P[0].x, h->P[1].x, h->P[2].x, h->P[3].x,
                               h->P[4].x, h->P[5].x, h->P[6].x, h->P[7].x) - r->o.x;
    const float8 py = (float8)(h->P[0].y, h->P[1].y, h->P[2].y, h->P[3].y,
                               h->P[4].y, h->P[5].y, h->P[6].y, h->P[7].y) - r->o.y;
    const float8 pz = (float8)(h->P[0].z, h->P[1].z, h->P[2].z, h->P[3].z,
                               h->P[4].z, h->P[5].z, h->P[6].z, h->P[7].z) - r->o.z;
    const float8 qx = r->kx == 0 ? px : (r->kx == 1 ? py : pz);
    const float8 qy = r->ky == 0 ? px : (r->ky == 1 ? py : pz);
    const float8 qz = r->kz == 0 ? px : (r->kz == 1 ? py : pz);
    *(float8 *)h->X = qx - r->sx * qz;
    *(float8 *)h->Y = qy - r->sy * qz;
    *(float8 *)h->Z = r->sz * qz;
}

/* The corners of face triangle j (TRAV_LT) gathered into the lanes of a float16 (lanes 12..15
 * repeat triangle 0 and are masked out). */
#define TRAV_GA(v) ((float16)(v.s0, v.s0, v.s1, v.s1, v.s0, v.s0, v.s2, v.s2, v.s0, v.s0, v.s4, v.s4, v.s0, v.s0, v.s0, v.s0))
#define TRAV_GB(v) ((float16)(v.s4, v.s6, v.s3, v.s7, v.s1, v.s5, v.s6, v.s7, v.s2, v.s3, v.s5, v.s7, v.s4, v.s4, v.s4, v.s4))
#define TRAV_GC(v) ((float16)(v.s6, v.s2, v.s7, v.s5, v.s5, v.s4, v.s7, v.s3, v.s3, v.s1, v.s7, v.s6, v.s6, v.s6, v.s6, v.s6))

/* Watertight test of the 12 face triangles, all at once in the lanes of float16 vectors and
 * without branches; the same operations, in the same order, as the per-triangle form:
 * U = Cx By - Cy Bx, V = Ax Cy - Ay Cx, W = Bx Ay - By Ax, a hit unless the signs are mixed,
 * det = U + V + W, t = (U Za + V Zb + W Zc) / det.  A triangle with an exactly-zero float edge
 * function is then redone alone in double (where the device has fp64), as before. */
NIF_INLINE void hex_tris(Hex *h)
{
    const float8 X = *(const float8 *)h->X, Y = *(const float8 *)h->Y, Z = *(const float8 *)h->Z;
    const float16 Ax = TRAV_GA(X), Ay = TRAV_GA(Y), Az = TRAV_GA(Z);
    const float16 Bx = TRAV_GB(X), By = TRAV_GB(Y), Bz = TRAV_GB(Z);
    const float16 Cx = TRAV_GC(X), Cy = TRAV_GC(Y), Cz = TRAV_GC(Z);
    const float16 U = Cx * By - Cy * Bx;
    const float16 V = Ax * Cy - Ay * Cx;
    const float16 W = Bx * Ay - By * Ax;
    const float16 zero = (float16)(0.0f);
    const int16 neg = (U < zero) | (V < zero) | (W < zero);
    const int16 pos = (U > zero) | (V > zero) | (W > zero);
    const int16 lane = (int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const int16 used = lane < (int16)(12);
    const int16 ins = ~(neg & pos) & used;
    const float16 dsum = U + V + W;
    const float16 det = ins ? dsum : zero;
    const float16 T = U * Az + V * Bz + W * Cz;
    const int16 ok = ins & (det != zero);
    const float16 t = ok ? T / (ok ? det : (float16)(1.0f)) : (float16)(INFINITY);
    *(float16 *)h->t = t;
    *(float16 *)h->det = det;
    *(float16 *)h->U = U;
    *(float16 *)h->V = V;
    *(float16 *)h->W = W;
#ifdef TRAV_HAVE_FP64
    const int16 zr = ((U == zero) | (V == zero) | (W == zero)) & used;
    /* rare: some triangle has an exactly-zero float edge function */
    if (zr.s0 | zr.s1 | zr.s2 | zr.s3 | zr.s4 | zr.s5 | zr.s6 | zr.s7 | zr.s8 | zr.s9 | zr.sa | zr.sb) {
        for (int j = 0; j < 12; ++j) {
            const int a = TRAV_LT[3 * j], b = TRAV_LT[3 * j + 1], c = TRAV_LT[3 * j + 2];
            const float Axj = h->X[a], Ayj = h->Y[a], Bxj = h->X[b], Byj = h->Y[b];
            const float Cxj = h->X[c], Cyj = h->Y[c];
            if (!(h->U[j] == 0.0f || h->V[j] == 0.0f || h->W[j] == 0.0f)) continue;
            float tj = INFINITY, dj = 0.0f;
            const double Ud = (double)Cxj * (double)Byj - (double)Cyj * (double)Bxj;
            const double Vd = (double)Axj * (double)Cyj - (double)Ayj * (double)Cxj;
            const double Wd = (double)Bxj * (double)Ayj - (double)Byj * (double)Axj;
            const double dd = Ud + Vd + Wd;
            if (!((Ud < 0.0 || Vd < 0.0 || Wd < 0.0) && (Ud > 0.0 || Vd > 0.0 || Wd > 0.0))
                && dd != 0.0) {
                const double Td = Ud * (double)h->Z[a] + Vd * (double)h->Z[b] + Wd * (double)h->Z[c];
                tj = (float)(Td / dd);
                dj = dd > 0.0 ? 1.0f : -1.0f;
                /* barycentric numerators scaled by the same (positive) factor */
                const double sc = 1.0 / (dd > 0.0 ? dd : -dd);
                h->U[j] = (float)(Ud * sc); h->V[j] = (float)(Vd * sc); h->W[j] = (float)(Wd * sc);
            }
            h->t[j] = tj; h->det[j] = dj;
        }
    }
#endif
}

NIF_INLINE void hex_hits(Hex *h, const TRay *r)
{
    hex_shear(h, &r->wt);
    hex_tris(h);
}

/* Generalized winding number of the 12 triangles at p (Van Oosterom-Strackee). */
inline float hex_winding(const Hex *h, const float3 p)
{
    float sum = 0.0f;
    for (int j = 0; j < 12; ++j) {
        const float3 a = h->P[TRAV_LT[3 * j]] - p;
        const float3 b = h->P[TRAV_LT[3 * j + 1]] - p;
        const float3 c = h->P[TRAV_LT[3 * j + 2]] - p;
        const float la = length(a), lb = length(b), lc = length(c);
        const float num = dot(a, cross(b, c));
        const float den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb;
        sum += 2.0f * atan2(num, den);
    }
    return sum / (4.0f * M_PI_F);
}

/* Group the hits (sorted by (t, triangle)) and decide inside/outside after each group
 * (rules: reference.traverse.voxel_intervals). */
inline void hex_groups(Hex *h, const TRay *r, const float e)
{
    /* fast path (almost every voxel of almost every ray): the entering hits form one group
     * and the leaving hits another, after it: one inside interval, no sort needed.  It gives
     * exactly what the general path gives in that case. */
    {
        float e0 = INFINITY, e1 = -INFINITY, l0 = INFINITY, l1 = -INFINITY;
        int ne = 0, nl = 0;
#pragma unroll
        for (int j = 0; j < 12; ++j) {
            const float t = h->t[j];
            if (t < INFINITY) {
                if (h->det[j] > 0.0f) { ++ne; e0 = NIF_MIN(e0, t); e1 = NIF_MAX(e1, t); }
                else { ++nl; l0 = NIF_MIN(l0, t); l1 = NIF_MAX(l1, t); }
            }
        }
        if (ne + nl == 0) { h->ng = 0; for (int j = 0; j < 12; ++j) h->gid[j] = -1; return; }
        if (ne > 0 && nl > 0 && e1 - e0 <= e && l1 - l0 <= e && l0 - e0 > e) {
#pragma unroll
            for (int j = 0; j < 12; ++j)
                h->gid[j] = h->t[j] < INFINITY ? (h->det[j] > 0.0f ? 0 : 1) : -1;
            h->ng = 2;
            h->g_t0[0] = e0; h->g_t1[0] = e1; h->g_ent[0] = 1; h->g_lea[0] = 0;
            h->g_t0[1] = l0; h->g_t1[1] = l1; h->g_ent[1] = 0; h->g_lea[1] = 1;
            h->after[0] = 1; h->after[1] = 0;
            return;
        }
    }
    int ord[12];
    int n = 0;
    for (int j = 0; j < 12; ++j) {
        h->gid[j] = -1;
        if (h->t[j] < INFINITY) {
            /* insertion by t; equal t keeps triangle order */
            int k = n;
            while (k > 0 && h->t[ord[k - 1]] > h->t[j]) { ord[k] = ord[k - 1]; --k; }
            ord[k] = j;
            ++n;
        }
    }
    int ng = 0;
    float cur = -INFINITY;
    for (int p = 0; p < n; ++p) {
        const int j = ord[p];
        const float tp = h->t[j];
        if (!(tp - cur <= e)) {
            h->g_t0[ng] = tp;
            h->g_ent[ng] = 0;
            h->g_lea[ng] = 0;
            ++ng;
            cur = tp;
        }
        const int g = ng - 1;
        h->gid[j] = g;
        h->g_t1[g] = tp;
        if (h->det[j] > 0.0f) h->g_ent[g] = 1;
        if (h->det[j] < 0.0f) h->g_lea[g] = 1;
    }
    h->ng = ng;
    for (int g = 0; g < ng; ++g) {
        int a;
        if (h->g_ent[g] && !h->g_lea[g]) a = 1;
        else if (h->g_lea[g] && !h->g_ent[g]) a = 0;
        else if (g + 1 >= ng) a = 0;
        else if (h->g_lea[g + 1] && !h->g_ent[g + 1]) a = 1;
        else if (h->g_ent[g + 1] && !h->g_lea[g + 1]) a = 0;
        else {
            const float tm = 0.5f * (h->g_t1[g] + h->g_t0[g + 1]);
            a = hex_winding(h, r->wt.o + tm * r->d) > 0.5f ? 1 : 0;
        }
        h->after[g] = (uchar)a;
    }
}

/* The first inside interval whose closing group starts at t >= thr: opening group *gs (its
 * first t *ts) and closing group *ge (-1 if never closed).  Returns 0 if there is none. */
inline int hex_interval(const Hex *h, const float thr, float *ts, int *gs, int *ge)
{
    int state = 0, start = -1;
    for (int g = 0; g < h->ng; ++g) {
        const int a = h->after[g];
        if (state == 0 && a == 1) start = g;
        if (state == 1 && a == 0) {
            if (h->g_t0[g] >= thr) { *ts = h->g_t0[start]; *gs = start; *ge = g; return 1; }
        }
        state = a;
    }
    if (state == 1) { *ts = h->g_t0[start]; *gs = start; *ge = -1; return 1; }
    return 0;
}

/* Among the triangles of group g, those whose hit is entering (want > 0) / leaving
 * (want < 0), or all of the group when none is; of these the smallest id whose face has a
 * usable neighbour (nb_ok: bit mask over the 6 faces), else the smallest id; -1 if the group
 * is empty (reference.traverse._pick). */
inline int hex_pick(const Hex *h, const int g, const int want, const int nb_ok)
{
    int has_kind = 0;
    for (int j = 0; j < 12; ++j)
        if (h->gid[j] == g && (want > 0 ? h->det[j] > 0.0f : h->det[j] < 0.0f)) has_kind = 1;
    int first = -1, pref = -1;
    for (int j = 0; j < 12; ++j) {
        if (h->gid[j] != g) continue;
        if (has_kind && !(want > 0 ? h->det[j] > 0.0f : h->det[j] < 0.0f)) continue;
        if (first < 0) first = j;
        if (pref < 0 && ((nb_ok >> (j >> 1)) & 1)) pref = j;
    }
    return pref >= 0 ? pref : first;
}

/* Rest point of a hit on local face triangle j of voxel (ox,oy,oz): barycentric map onto the
 * rest triangle, face-plane coordinate exact, the others clamped to the voxel. */
inline float3 rest_on_face(const int4 vx, const int j, const float U, const float V,
                           const float W, const float det, const float h)
{
    const float inv = 1.0f / det;
    const float b[3] = {U * inv, V * inv, W * inv};
    float l[3] = {0.0f, 0.0f, 0.0f};
    for (int k = 0; k < 3; ++k) {
        const int c = TRAV_LT[3 * j + k];
        if (c & 1) l[0] += b[k];
        if (c & 2) l[1] += b[k];
        if (c & 4) l[2] += b[k];
    }
    for (int a = 0; a < 3; ++a) l[a] = NIF_CLAMP01(l[a]);
    const int f = j >> 1;
    l[f >> 1] = (float)(f & 1);
    return (float3)(((float)vx.x + l[0]) * h, ((float)vx.y + l[1]) * h, ((float)vx.z + l[2]) * h);
}

/* Rest point of a deformed point p inside the voxel: Newton on the trilinear map from the
 * centre, uvw clamped to [0,1]^3 after each step (reference.traverse.newton_rest). */
inline float3 newton_rest(const float3 P[8], const float3 p, const int4 vx, const float h)
{
    float u = 0.5f, v = 0.5f, w = 0.5f;
    for (int it = 0; it < TRAV_NEWTON_ITERS; ++it) {
        float3 X = (float3)(0.0f), Ju = (float3)(0.0f), Jv = (float3)(0.0f), Jw = (float3)(0.0f);
        for (int c = 0; c < 8; ++c) {
            const float fu = (c & 1) ? u : 1.0f - u;
            const float fv = (c & 2) ? v : 1.0f - v;
            const float fw = (c & 4) ? w : 1.0f - w;
            const float su = (c & 1) ? 1.0f : -1.0f;
            const float sv = (c & 2) ? 1.0f : -1.0f;
            const float sw = (c & 4) ? 1.0f : -1.0f;
            X += (fu * fv * fw) * P[c];
            Ju += (su * fv * fw) * P[c];
            Jv += (fu * sv * fw) * P[c];
            Jw += (fu * fv * sw) * P[c];
        }
        const float3 rr = X - p;
        /* solve [Ju Jv Jw] s = rr by Cramer's rule */
        const float3 cvw = cross(Jv, Jw);
        const float dt = dot(Ju, cvw);
        if (!(NIF_ABS(dt) > 1e-30f)) break;
        const float id = 1.0f / dt;
        const float s0 = dot(rr, cvw) * id;
        const float s1 = dot(Ju, cross(rr, Jw)) * id;
        const float s2 = dot(Ju, cross(Jv, rr)) * id;
        u = NIF_CLAMP01(u - s0);
        v = NIF_CLAMP01(v - s1);
        w = NIF_CLAMP01(w - s2);
    }
    return (float3)(((float)vx.x + u) * h, ((float)vx.y + v) * h, ((float)vx.z + w) * h);
}

/* ------------------------------------------------------------------ BVH query */

typedef struct {
    TRay ray;
    float c, e;   /* cursor and tolerance of this query */
} QPayload;

typedef struct {
    int voxel;    /* -1: none */
    int kind;     /* 1 entered, 2 inside */
    int tri;
    float key;
    float U, V, W, det;
} QHit;

/* Event of voxel w for a query at cursor c (reference.traverse._query): the first inside
 * interval closing at >= c + e; inside when it opened at <= c - e, else entered at its
 * opening (snapped to c within e).  Ties of the key go to the smaller voxel id. */
inline float query_voxel(const int w, const float tmax_cut, const QPayload *q, QHit *hit,
                         __global const float *corners, __global const uchar *skip)
{
    if (skip[w]) return INFINITY;
    Hex h;
    hex_load(&h, corners, w);
    hex_shear(&h, &q->ray.wt);
    {
        float x0 = h.X[0], x1 = h.X[0], y0 = h.Y[0], y1 = h.Y[0], z0 = h.Z[0], z1 = h.Z[0];
#pragma unroll
        for (int c = 1; c < 8; ++c) {
            x0 = NIF_MIN(x0, h.X[c]); x1 = NIF_MAX(x1, h.X[c]);
            y0 = NIF_MIN(y0, h.Y[c]); y1 = NIF_MAX(y1, h.Y[c]);
            z0 = NIF_MIN(z0, h.Z[c]); z1 = NIF_MAX(z1, h.Z[c]);
        }
#ifdef TRAV_HAVE_FP64
        /* All 8 sheared corners strictly on one side of the ray (x or y of ray space): no
         * face triangle can be hit.  Exact, not a tolerance: a float edge function has the
         * exact sign or is zero, and a zero is redone in double, where the products of
         * floats are exact; so a hit needs the origin inside the closed projected triangle.
         * (Without fp64 a float zero is accepted as is, so the reject could differ.) */
        if (x0 > 0.0f || x1 < 0.0f || y0 > 0.0f || y1 < 0.0f) return INFINITY;
#endif
        /* Every hit t is a convex combination of its triangle's Z values, computed with a
         * few roundings: t >= min Z - 8 ulp(max |Z|).  When even that lies beyond the best key
         * + e, the voxel is rejected below anyway (tfirst > key + e): skip the triangles.
         * The margin 2^-18 max|Z| is 8x the rounding bound. */
        const float za = NIF_MAX(NIF_ABS(z0), NIF_ABS(z1));
        if (z0 - za * 3.814697265625e-06f > hit->key + q->e) return INFINITY;
    }
    hex_tris(&h);
    /* no event can beat the current best when every hit lies beyond it (an inside event
     * needs a hit before the cursor, an entered one has its key at a hit or the cursor) */
    float tfirst = INFINITY;
#pragma unroll
    for (int j = 0; j < 12; ++j) tfirst = NIF_MIN(tfirst, h.t[j]);
    if (tfirst > hit->key + q->e) return INFINITY;
    hex_groups(&h, &q->ray, q->e);
    float ts;
    int gs, ge;
    if (!hex_interval(&h, q->c + q->e, &ts, &gs, &ge)) return INFINITY;
    /* an interval that never closes (float32 rounding of a ray nearly in a face's plane:
     * a leaving hit before an entering one) has no exit, so trav_next would take the
     * segment for a touch and ask again at the same cursor, in a loop until the step
     * guard: the query accepts exactly what the exit accepts */
    if (ge < 0) return INFINITY;
    const int inside = ts <= q->c - q->e;
    const float key = inside ? q->c : (ts < q->c + TRAV_SNAP * q->e ? q->c : ts);
    if (!inside && key > q->ray.tmax) return INFINITY;
    const int better = key < hit->key || (key == hit->key && w < hit->voxel);
    if (!better) return INFINITY;
    hit->voxel = w;
    hit->kind = inside ? 2 : 1;
    hit->key = key;
    if (!inside) {
        const int j = hex_pick(&h, gs, 1, 0);
        hit->tri = j;
        hit->U = h.U[j]; hit->V = h.V[j]; hit->W = h.W[j]; hit->det = h.det[j];
    } else {
        hit->tri = -1;
    }
    return key < tmax_cut ? key : tmax_cut;
}

#include "bvh_traverse.h"   /* the shared part only: bvh_box_ray, bvh_box_hit, node layout */

/* Closest-event traversal of one pose's BVH for a query.  The same walk as the closest-hit
 * function of bvh_traverse.h (same conservative box test, leaf children tested in place, the
 * same near-first order, ties to the first child, and the same culling by the best key), so
 * it visits the same leaves in the same order; only the node layout differs: `packed`
 * (written by pack_nodes after every refit) holds for internal node k the boxes of its two
 * children at packed[4k .. 4k+3] = (lo_a, hi_a, lo_b, hi_b), with lo.w = the child's node
 * index (internal) or ~primitive (leaf), so one 64-byte record per visit and no dependent
 * load of the children.  `root` is the pose's node array (cl/bvh.cl layout) for the root
 * box.  *status |= BVH_STATUS_OVERFLOW when the stack was full. */
inline float trav_closest(__global const float4 *root, __global const float4 *packed,
                          const int num_prims, const float tmin, const float tmax,
                          const QPayload *q, QHit *hit, int *status,
                          __global const float *corners, __global const uchar *skip)
{
    if (num_prims <= 0) return INFINITY;
    const float4 root_lo = root[0], root_hi = root[1];
    const BvhBoxRay br = bvh_box_ray(q->ray.wt.o, q->ray.d, root_lo, root_hi);
    float t_best = INFINITY;
    float t_cut = tmax;
    float t_enter;
    if (!bvh_box_hit(root_lo, root_hi, &br, tmin, t_cut, &t_enter)) return INFINITY;
    if (num_prims == 1) {
        const float t = query_voxel(as_int(root_lo.w), t_cut, q, hit, corners, skip);
        return t < t_cut ? t : INFINITY;
    }
    int stack_node[BVH_STACK_SIZE];
    float stack_t[BVH_STACK_SIZE];
    int sp = 0;
    int node = 0;
    for (;;) {
        __global const float4 *rec = packed + 4 * (size_t)node;
        const float4 alo = rec[0], ahi = rec[1], blo = rec[2], bhi = rec[3];
        const int a = as_int(alo.w), b = as_int(blo.w);
        float ta, tb;
        int ha = bvh_box_hit(alo, ahi, &br, tmin, t_cut, &ta);
        int hb = bvh_box_hit(blo, bhi, &br, tmin, t_cut, &tb);
        if (ha && a < 0) {
            const float t = query_voxel(~a, t_cut, q, hit, corners, skip);
            if (t < t_cut) { t_cut = t; t_best = t; }
            ha = 0;
        }
        if (hb && b < 0) {
            const float t = query_voxel(~b, t_cut, q, hit, corners, skip);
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
                *status |= BVH_STATUS_OVERFLOW;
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

/* ------------------------------------------------------------------ 4-wide BVH */

#ifndef TRAV_BVH_WIDE
#define TRAV_BVH_WIDE 1          /* 1: queries walk the 4-wide records of pack_wide */
#endif
#ifndef TRAV_WIDE_STACK
#define TRAV_WIDE_STACK 96       /* <= 31 wide levels x 3 pushes (see trav_closest_wide) */
#endif
#define TRAV_WIDE_EMPTY 0x7fffffff
/* float4 per binary internal node of the `packed` records, per pose */
#if TRAV_BVH_WIDE
#define TRAV_PACK_STRIDE 8
#else
#define TRAV_PACK_STRIDE 4
#endif

/* Closest-event traversal of one pose's BVH through its 4-wide records (pack_wide, after
 * every refit/rebuild): binary internal node k's record wide[8k .. 8k+7] holds, as
 * structure of arrays, the boxes of up to 4 nodes -- k's children, an internal child
 * replaced by its own two children -- lo.x, lo.y, lo.z, hi.x, hi.y, hi.z (one float4 each:
 * lane j = slot j), then the slots' ids (as int: an internal node's index, whose own record
 * continues the walk, ~primitive for a leaf, TRAV_WIDE_EMPTY for an unused slot).  One
 * float4 slab test serves the 4 boxes, with the arithmetic of bvh_box_hit lane by lane (the
 * same conservative boxes).  Leaves are tested in place in slot order; internal hits are
 * visited nearest entry first, the others pushed far-first; a popped entry is skipped only
 * when its entry lies strictly beyond the best key.  The answer is the smallest (key, voxel)
 * over the voxels whose boxes the ray enters, as with the binary walk; only ties within the
 * snapping tolerance (query_voxel's conservative early rejects depend on the order) may
 * resolve to another voxel.  A path has at most 31 wide levels (62 binary ones, see
 * bvh_traverse.h) and each visit pushes at most 3 entries: TRAV_WIDE_STACK = 96 cannot
 * overflow; *status |= BVH_STATUS_OVERFLOW if it did. */
inline float trav_closest_wide(__global const float4 *root, __global const float4 *wide,
                               const int num_prims, const float tmin, const float tmax,
                               const QPayload *q, QHit *hit, int *status,
                               __global const float *corners, __global const uchar *skip)
{
    if (num_prims <= 0) return INFINITY;
    const float4 root_lo = root[0], root_hi = root[1];
    const BvhBoxRay br = bvh_box_ray(q->ray.wt.o, q->ray.d, root_lo, root_hi);
    float t_best = INFINITY;
    float t_cut = tmax;
    float t_enter;
    if (!bvh_box_hit(root_lo, root_hi, &br, tmin, t_cut, &t_enter)) return INFINITY;
    if (num_prims == 1) {
        const float t = query_voxel(as_int(root_lo.w), t_cut, q, hit, corners, skip);
        return t < t_cut ? t : INFINITY;
    }
    int stack_node[TRAV_WIDE_STACK];
    float stack_t[TRAV_WIDE_STACK];
    int sp = 0;
    int node = 0;
    const float4 olx = (float4)(br.org_lo.x), oly = (float4)(br.org_lo.y), olz = (float4)(br.org_lo.z);
    const float4 ohx = (float4)(br.org_hi.x), ohy = (float4)(br.org_hi.y), ohz = (float4)(br.org_hi.z);
    const float4 ivx = (float4)(br.inv.x), ivy = (float4)(br.inv.y), ivz = (float4)(br.inv.z);
    const float4 tmin4 = (float4)(tmin);
    for (;;) {
        __global const float4 *rec = wide + 8 * (size_t)node;
        const float4 ax = (rec[0] - olx) * ivx, bx = (rec[3] - ohx) * ivx;
        const float4 ay = (rec[1] - oly) * ivy, by = (rec[4] - ohy) * ivy;
        const float4 az = (rec[2] - olz) * ivz, bz = (rec[5] - ohz) * ivz;
        const int4 ch = as_int4(rec[6]);
        float4 tn = NIF_MAX(NIF_MAX(NIF_MIN(ax, bx), NIF_MIN(ay, by)), NIF_MIN(az, bz));
        float4 tf = NIF_MIN(NIF_MIN(NIF_MAX(ax, bx), NIF_MAX(ay, by)), NIF_MAX(az, bz));
        tn = NIF_MAX(tn, tmin4);
        tf = NIF_MIN(tf, (float4)(t_cut));
        const int4 hm = (tn <= tf) & (ch != (int4)(TRAV_WIDE_EMPTY));
        const float tv[4] = {tn.x, tn.y, tn.z, tn.w};
        const int cv[4] = {ch.x, ch.y, ch.z, ch.w};
        const int hv[4] = {hm.x, hm.y, hm.z, hm.w};
        /* the hit slots sorted by entry (insertion; ties keep slot order) */
        int on[4];
        float ot[4];
        int no = 0;
        for (int j = 0; j < 4; ++j) {
            if (!hv[j]) continue;
            int k = no;
            while (k > 0 && ot[k - 1] > tv[j]) { ot[k] = ot[k - 1]; on[k] = on[k - 1]; --k; }
            ot[k] = tv[j];
            on[k] = cv[j];
            ++no;
        }
        /* nearest first: leaves tested in place, internal nodes still in reach kept */
        int cn[4];
        float ct[4];
        int nc = 0;
        for (int k = 0; k < no; ++k) {
            if (!(ot[k] <= t_cut)) break;
            if (on[k] < 0) {
                const float t = query_voxel(~on[k], t_cut, q, hit, corners, skip);
                if (t < t_cut) { t_cut = t; t_best = t; }
            } else {
                ct[nc] = ot[k];
                cn[nc] = on[k];
                ++nc;
            }
        }
        int next = -1;
        if (nc > 0) {
            next = cn[0];
            for (int k = nc - 1; k >= 1; --k) {
                if (sp < TRAV_WIDE_STACK) {
                    stack_node[sp] = cn[k];
                    stack_t[sp] = ct[k];
                    ++sp;
                } else {
                    *status |= BVH_STATUS_OVERFLOW;
                }
            }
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

/* One query: returns 1 and fills *hit when an event exists.  `packed` holds the pose's
 * 4-wide records (TRAV_BVH_WIDE, pack_wide) or binary child-box records (pack_nodes). */
inline int trav_query(const TRay *r, const float c, __global const float4 *nodes,
                      __global const float4 *packed, const int N,
                      __global const float *corners, __global const uchar *skip, QHit *hit,
                      int *bst)
{
    QPayload q;
    q.ray = *r;
    q.c = c;
    q.e = trav_eps(r, c);
    hit->voxel = -1;
    hit->key = INFINITY;
    hit->tri = -1;
    hit->kind = 0;
    const float tq = r->tmax < INFINITY ? r->tmax + trav_eps(r, r->tmax) : INFINITY;
#if TRAV_BVH_WIDE
    trav_closest_wide(nodes, packed, N, c - q.e, tq, &q, hit, bst, corners, skip);
#else
    trav_closest(nodes, packed, N, c - q.e, tq, &q, hit, bst, corners, skip);
#endif
    return hit->voxel >= 0;
}

/* ------------------------------------------------------------------ per-ray state machine */

/* Where a ray's traversal stands: phase 0 = a BVH query at cursor `cur` is next, 1 = the
 * segment in voxel cv starting at ct0 (entry triangle ce, -1 = starts inside; rest point cr)
 * is next, 2 = done.  steps/nq count voxel steps + queries and queries; status gets
 * TRAV_GUARD; bst the BVH stack-overflow flag. */
typedef struct {
    int phase;
    float cur;
    int cv, ce;
    float ct0;
    float3 cr;
    int steps, nq, status, bst;
} TState;

/* One segment: voxel (occupied index), t0/t1, rest r0/r1, entry/exit local face triangle
 * (-1: starts / ends inside). */
typedef struct {
    int voxel;
    float t0, t1;
    float3 r0, r1;
    int entry, exit;
} TSeg;

NIF_INLINE void trav_state_start(TState *s, const float tmin)
{
    s->phase = 0;
    s->cur = tmin;
    s->cv = -1;
    s->ce = -1;
    s->ct0 = 0.0f;
    s->cr = (float3)(0.0f);
    s->steps = 0;
    s->nq = 0;
    s->status = 0;
    s->bst = 0;
}

/* Advance ray r (tmax: its tmax) to its next segment: returns 1 with *sg filled and the state
 * moved past it, 0 when the ray has no more (then phase is 2; status has TRAV_GUARD when the
 * step guard stopped it).  The rules of reference.traverse; qlog (qcap > 0) logs the cursors
 * of the first qcap queries at qlog[qbase + k]. */
NIF_INLINE int trav_next(TState *s, TSeg *sg, const TRay *r, const float tmax, const float h,
                          const int max_steps, const int N,
                          __global const float *cb, __global const uchar *sb,
                          __global const float4 *nb, __global const float4 *pb,
                          __global const int *nbr, __global const int *occ,
                          __global float *qlog, const size_t qbase, const int qcap)
{
    Hex hx;
    while (s->phase != 2) {
        if (s->steps >= max_steps) { s->status |= TRAV_GUARD; s->phase = 2; return 0; }
        ++s->steps;
        if (s->phase == 0) {
            if (s->nq < qcap) qlog[qbase + s->nq] = s->cur;
            ++s->nq;
            QHit qh;
            if (!trav_query(r, s->cur, nb, pb, N, cb, sb, &qh, &s->bst)) { s->phase = 2; return 0; }
            s->cv = qh.voxel;
            s->ct0 = qh.key;
            const int4 vx = TRAV_LD4I(s->cv, occ);
            if (qh.kind == 1) {
                s->ce = qh.tri;
                s->cr = rest_on_face(vx, qh.tri, qh.U, qh.V, qh.W, qh.det, h);
            } else {
                s->ce = -1;
                Hex hq;
                hex_load(&hq, cb, s->cv);
                s->cr = newton_rest(hq.P, r->wt.o + s->ct0 * r->d, vx, h);
            }
            s->phase = 1;
        }
        /* phase 1: the segment in cv starting at ct0 */
        const int cv = s->cv;
        const float ct0 = s->ct0;
        if (ct0 >= tmax) { s->phase = 2; return 0; }
        hex_load(&hx, cb, cv);
        hex_hits(&hx, r);
        const float e0 = trav_eps(r, ct0);
        hex_groups(&hx, r, e0);
        float ts;
        int gs, ge;
        int ok = hex_interval(&hx, ct0 + e0, &ts, &gs, &ge);
        ok = ok && ts <= ct0 + TRAV_SNAP * e0 && ge >= 0;
        int nb_ok = 0;
        for (int f = 0; f < 6; ++f) {
            const int n = nbr[6 * cv + f];
            if (n >= 0 && !sb[n]) nb_ok |= 1 << f;
        }
        const int j = ok ? hex_pick(&hx, ge, -1, nb_ok) : -1;
        if (j < 0) {           /* only touched (or crossed in less than eps): query */
            s->cur = ct0;
            s->phase = 0;
            continue;
        }
        sg->voxel = cv;
        sg->t0 = ct0;
        sg->r0 = s->cr;
        sg->entry = s->ce;
        const int4 vx = TRAV_LD4I(cv, occ);
        const float tex = hx.t[j];
        if (tex > tmax) {
            sg->t1 = tmax;
            sg->exit = -1;
            sg->r1 = newton_rest(hx.P, r->wt.o + tmax * r->d, vx, h);
            s->phase = 2;
            return 1;
        }
        const float t1 = NIF_MAX(tex, ct0);
        const float3 r1 = rest_on_face(vx, j, hx.U[j], hx.V[j], hx.W[j], hx.det[j], h);
        sg->t1 = t1;
        sg->r1 = r1;
        sg->exit = j;
        const int f = j >> 1;
        if ((nb_ok >> f) & 1) {
            s->cv = nbr[6 * cv + f];
            s->ce = TRAV_TWIN[j];
            s->ct0 = t1;
            s->cr = r1;
        } else {
            s->cur = t1;
            s->phase = 0;
        }
        return 1;
    }
    return 0;
}

#endif
