/* The device-resident query pipeline of nif_cl (nif_cl.query.QueryEngine): a wavefront loop
 * over the rays still undecided, every per-ray state on the device.  OpenCL C 1.2; builds
 * bare.  Float64 twin: nif_cl/reference/query.py (and the twins it composes:
 * reference.traverse for the segments, nif_cl.windows for the reconstruction and J^-T).
 *
 * One iteration over the m rows of the active list `rows` (ray ids of the chunk):
 *   query_advance  per active ray: continue its traversal (cl/hexahedron.h trav_next, the
 *                  same rules and float32 arithmetic as cl/traverse.cl, so the segments are
 *                  bit for bit those of Traverser.traverse) by up to K segments, the ray's
 *                  next window; a ray with a window gets a window row j (atomic counter:
 *                  only those are inferred) holding its ray id, the window (voxel, t0, t1,
 *                  r0, r1 per slot, the number of valid slots) and the encoder's inputs
 *                  (points r0_0, r1_0, r0_1, ..., their validity, the K segment flags; empty
 *                  slots zero); a ray without one is done (a miss).
 *   (the field's encode_forward + write_flags + mlp_infer on the window rows, unchanged)
 *   query_decide   per window row: p(hit) > 0.5 decides the ray: the hit's t is rebuilt from the
 *                  predicted distance (distance space rest or deformed), kept when
 *                  tmin < t < tmax, with the deformed normal (J^-T of the rest normal, or the
 *                  predicted one normalized), albedo and material; else the ray is appended
 *                  to the next active list (atomic counter) if its traversal goes on.
 * The host reads one small counter block twice per iteration (the window rows' and the next
 * list's lengths, the error counters) and the per-ray outputs once per chunk.
 *
 * Per-ray traversal state between iterations (TState of cl/hexahedron.h):
 *   st_i int[5n]   phase, cv, ce, steps, status (TRAV_GUARD | TRAV_STACK)
 *   st_f float[5n] cur, ct0, cr.xyz
 * The step guard counts the steps of the whole ray.
 *
 * The reconstruction and the normal transform are computed in `real` = double where the
 * device has cl_khr_fp64 (then they repeat the float64 host formulas of nif_cl.windows
 * operation for operation), else float (within float32 rounding of them).  Define
 * QUERY_FORCE_FLOAT to take the float path on any device (tests).
 *
 * Network output columns (cl/mlp.cl): 0 p(hit), 1 distance, 2-4 normal, 5-7 albedo.
 *
 * QUERY_KEEP_WINDOW (a model with a separate albedo field, ModelConfig.albedo_field; shaded
 * queries only): a hit also keeps its deciding window, the K slots' rest points r0, r1
 * (o_win, 6K floats a ray: r0.xyz r1.xyz per slot, zeros in empty slots, the encoder's
 * points) and its number of valid slots (o_wn); the host asks the albedo field at those
 * windows, once per hit ray.  The parity rule keeps its candidate's window the same way.
 *
 * QUERY_PARITY (K = 1): the run-parity rule of nif_cl.rt.parity.  query_advance also writes
 * each window's w_pin / w_pout (the labels of the empty rest cells across its segment's
 * entry / exit face, -1 for none; `labels` the (R,R,R) uchar cell labels 0 exterior,
 * 1 interior, 2 occupied); query_decide keeps per ray the run's label (pr_lab) and its best
 * candidate below the threshold (pr_best, cand_*), and decides the ray with it at a run end
 * whose label differs from the run's.
 */
#include "hexahedron.h"

#ifndef QUERY_K
#define QUERY_K 1
#endif
#ifndef QUERY_HIT_THRESHOLD      /* a window decides its ray when p(hit) > this */
#define QUERY_HIT_THRESHOLD 0.5f
#endif
#ifndef QUERY_DIST_REST
#define QUERY_DIST_REST 1      /* 1: distance_space "rest", 0: "deformed" */
#endif
#ifndef QUERY_NORMAL_REST
#define QUERY_NORMAL_REST 1    /* 1: normal_space "rest" (J^-T), 0: "deformed" */
#endif
#ifndef QUERY_KEEP_WINDOW
#define QUERY_KEEP_WINDOW 0    /* 1: a hit keeps its window's rest points (albedo field) */
#endif
#ifndef QUERY_PARITY
#define QUERY_PARITY 0         /* 1: the run-parity rule (nif_cl.rt.parity; K = 1 only) */
#endif
#if QUERY_PARITY && QUERY_K != 1
#error "the parity rule needs K = 1 windows"
#endif

#if defined(TRAV_HAVE_FP64) && !defined(QUERY_FORCE_FLOAT)
typedef double real;
#define REAL_SQRT(x) sqrt(x)
#else
typedef float real;
#define REAL_SQRT(x) sqrt(x)
#endif

#define Q_FINITE(x) (((x) - (x)) == 0.0f)

/* counters[0] next active count, [1] window rows written by query_advance, [2] non-finite
 * rest points in valid slots, [3] non-finite network inputs (mlp_infer's counter, summed
 * over iterations) */

__kernel void query_init(const int n, __global int *rows, __global const float *tmins,
                         __global int *st_i, __global float *st_f,
                         __global uchar *o_hit, __global real *o_t, __global real *o_normal,
                         __global float *o_albedo, __global int *o_material,
                         __global int *pr_lab, __global float *pr_best)
{
    const int i = get_global_id(0);
    if (i >= n) return;
#if QUERY_PARITY
    pr_lab[i] = -1;
    pr_best[i] = -1.0f;
#endif
    rows[i] = i;
    st_i[5 * i] = 0;
    st_i[5 * i + 1] = -1;
    st_i[5 * i + 2] = -1;
    st_i[5 * i + 3] = 0;
    st_i[5 * i + 4] = 0;
    st_f[5 * i] = tmins[i];
    st_f[5 * i + 1] = 0.0f;
    st_f[5 * i + 2] = 0.0f;
    st_f[5 * i + 3] = 0.0f;
    st_f[5 * i + 4] = 0.0f;
    o_hit[i] = 0;
    o_t[i] = (real)INFINITY;
    o_normal[3 * i] = 0; o_normal[3 * i + 1] = 0; o_normal[3 * i + 2] = 0;
    o_albedo[3 * i] = 0.0f; o_albedo[3 * i + 1] = 0.0f; o_albedo[3 * i + 2] = 0.0f;
    o_material[i] = -1;
}

__kernel void query_advance(const int m, __global const int *rows,
                            const int max_steps, const int N, const int R,
                            __global const float *corners, __global const int *nbr,
                            __global const int *occ, __global const uchar *skip,
                            __global const float4 *nodes, __global const float4 *packed,
                            __global const float *origins, __global const float *dirs,
                            __global const float *tmaxs,
                            __global int *st_i, __global float *st_f, __global int *w_ray,
                            __global int *w_voxel, __global float *w_t0, __global float *w_t1,
                            __global float *w_r0, __global float *w_r1, __global int *w_n,
                            __global float *points, __global uchar *point_valid,
                            __global uchar *flags, volatile __global int *counters,
                            __global const uchar *labels, __global int *w_pin,
                            __global int *w_pout)
{
    const int i = get_global_id(0);
    if (i >= m) return;
    const int ray = rows[i];
    const float h = 1.0f / (float)R;
    const float tmax = tmaxs[ray];
    const TRay r = trav_setup(NIF_LD3(ray, origins), NIF_LD3(ray, dirs), tmax);
    TState s;
    s.phase = st_i[5 * ray];
    s.cv = st_i[5 * ray + 1];
    s.ce = st_i[5 * ray + 2];
    s.steps = st_i[5 * ray + 3];
    s.status = st_i[5 * ray + 4];
    s.cur = st_f[5 * ray];
    s.ct0 = st_f[5 * ray + 1];
    s.cr = (float3)(st_f[5 * ray + 2], st_f[5 * ray + 3], st_f[5 * ray + 4]);
    s.nq = 0;
    s.bst = 0;
    int nv = 0;
    TSeg sg[QUERY_K];
    for (int k = 0; k < QUERY_K; ++k) {
        if (nv < k) break;
        if (trav_next(&s, &sg[k], &r, tmax, h, max_steps, N, corners, skip, nodes, packed,
                      nbr, occ, (__global float *)0, 0, 0))
            ++nv;
        else
            break;
    }
    int status = s.status;
    if (s.bst) status |= TRAV_STACK;
    st_i[5 * ray] = s.phase;
    st_i[5 * ray + 1] = s.cv;
    st_i[5 * ray + 2] = s.ce;
    st_i[5 * ray + 3] = s.steps;
    st_i[5 * ray + 4] = status;
    st_f[5 * ray] = s.cur;
    st_f[5 * ray + 1] = s.ct0;
    st_f[5 * ray + 2] = s.cr.x;
    st_f[5 * ray + 3] = s.cr.y;
    st_f[5 * ray + 4] = s.cr.z;
    if (nv == 0) return;                 /* no window left: the ray is a miss */
    /* a window row of its own (compacted: only rays with a window are inferred) */
    const int j = atomic_inc(&counters[1]);
    w_ray[j] = ray;
    w_n[j] = nv;
#if QUERY_PARITY
    {
        /* labels of the empty cells across the segment's entry / exit faces (rt.parity) */
        const int4 c = TRAV_LD4I(sg[0].voxel, occ);
        const int tri[2] = {sg[0].entry, sg[0].exit};
        int lb[2];
        for (int e = 0; e < 2; ++e) {
            lb[e] = -1;
            if (tri[e] < 0) continue;
            const int f = tri[e] >> 1, ax = f >> 1, step = (f & 1) ? 1 : -1;
            int q[3] = {c.x, c.y, c.z};
            q[ax] += step;
            if (q[ax] < 0 || q[ax] >= R) { lb[e] = 0; continue; }   /* outside: exterior */
            const int v = labels[((size_t)q[0] * R + q[1]) * R + q[2]];
            lb[e] = v == 2 ? -1 : v;
        }
        w_pin[j] = lb[0];
        w_pout[j] = lb[1];
    }
#endif
    const size_t wb = (size_t)j * QUERY_K;
    for (int k = 0; k < QUERY_K; ++k) {
        const int got = k < nv;
        const size_t w = wb + (size_t)k;
        __global float *pt = points + (w * 2) * 3;
        if (got) {
            w_voxel[w] = sg[k].voxel;
            w_t0[w] = sg[k].t0;
            w_t1[w] = sg[k].t1;
            NIF_ST3(sg[k].r0, w, w_r0);
            NIF_ST3(sg[k].r1, w, w_r1);
            pt[0] = sg[k].r0.x; pt[1] = sg[k].r0.y; pt[2] = sg[k].r0.z;
            pt[3] = sg[k].r1.x; pt[4] = sg[k].r1.y; pt[5] = sg[k].r1.z;
            if (!(Q_FINITE(sg[k].r0.x) && Q_FINITE(sg[k].r0.y) && Q_FINITE(sg[k].r0.z) &&
                  Q_FINITE(sg[k].r1.x) && Q_FINITE(sg[k].r1.y) && Q_FINITE(sg[k].r1.z)))
                atomic_inc(&counters[2]);
        } else {
            w_voxel[w] = -1;
            w_t0[w] = 0.0f;
            w_t1[w] = 0.0f;
            NIF_ST3((float3)(0.0f), w, w_r0);
            NIF_ST3((float3)(0.0f), w, w_r1);
            pt[0] = 0.0f; pt[1] = 0.0f; pt[2] = 0.0f;
            pt[3] = 0.0f; pt[4] = 0.0f; pt[5] = 0.0f;
        }
        const uchar vu = got ? (uchar)1 : (uchar)0;
        point_valid[2 * w] = vu;
        point_valid[2 * w + 1] = vu;
        flags[w] = vu;
    }
}

inline real q_clip(const real x, const real lo, const real hi)
{
    const real a = x > lo ? x : lo;      /* np.clip = min(max(x, lo), hi) */
    return a < hi ? a : hi;
}

/* The rest-space chord length |r1 - r0| of window slot w (np.linalg.norm's order). */
inline real q_chord(__global const float *w_r0, __global const float *w_r1, const size_t w)
{
    const real dx = (real)w_r1[3 * w] - (real)w_r0[3 * w];
    const real dy = (real)w_r1[3 * w + 1] - (real)w_r0[3 * w + 1];
    const real dz = (real)w_r1[3 * w + 2] - (real)w_r0[3 * w + 2];
    return REAL_SQRT(dx * dx + dy * dy + dz * dz);
}

/* Rebuild window row i's hit (nif_cl.windows.Windows.reconstruct, then with `shade` the
 * deformed normal): *t_out and n_out; returns 1 when tmin < t < tmax. */
inline int q_rebuild(const int i, const int ray, const int nv, __global const float *z,
                     __global const real *net_real, const int use_real,
                     __global const int *w_voxel, __global const float *w_t0,
                     __global const float *w_t1, __global const float *w_r0,
                     __global const float *w_r1, __global const real *tmins,
                     __global const real *tmaxs, const int shade, const int R,
                     __global const float *corners, __global const int *occ,
                     real *t_out, real n_out[3])
{
    const size_t wb = (size_t)i * QUERY_K;
    /* a host network's (test oracle's) distance and normal may be float64: net_real */
    real D = use_real ? net_real[4 * i] : (real)z[1];
    if (!((D - D) == (real)0)) D = (real)0;    /* non-finite -> 0 */
    int k = 0;
    real s = 0;
    real t;
#if QUERY_DIST_REST
    {
        real L[QUERY_K], cend[QUERY_K];
        real acc = 0;
        int last_usable = -1;
        for (int j = 0; j < QUERY_K; ++j) {
            L[j] = j < nv ? q_chord(w_r0, w_r1, wb + j) : (real)0;
            acc = j == 0 ? L[j] : acc + L[j];
            cend[j] = acc;
            if (j < nv && L[j] > (real)0) last_usable = j;
        }
        D = q_clip(D, (real)0, cend[QUERY_K - 1]);
        int found = -1;
        for (int j = 0; j < QUERY_K; ++j)
            if (found < 0 && j < nv && L[j] > (real)0 && D <= cend[j]) found = j;
        k = found >= 0 ? found : (last_usable >= 0 ? last_usable : 0);
        const real Lk = L[k];
        const real cstart = cend[k] - L[k];
        s = Lk > (real)0 ? (D - cstart) / Lk : (real)0;
        s = q_clip(s, (real)0, (real)1);
        const real t0k = (real)w_t0[wb + k], t1k = (real)w_t1[wb + k];
        t = t0k + s * (t1k - t0k);
    }
#else
    {
        const real tf = (real)w_t0[wb], tl = (real)w_t1[wb + nv - 1];
        t = q_clip(tf + D, tf, tl);
        real best = (real)INFINITY;
        for (int j = 0; j < nv; ++j) {
            const real a = (real)w_t0[wb + j] - t, b = t - (real)w_t1[wb + j];
            const real gap = (a > (real)0 ? a : (real)0) + (b > (real)0 ? b : (real)0);
            if (gap < best) { best = gap; k = j; }
        }
        const real t0k = (real)w_t0[wb + k], t1k = (real)w_t1[wb + k];
        const real tk = q_clip(t, t0k, t1k);
        const real dt = t1k - t0k;
        s = dt > (real)0 ? (tk - t0k) / dt : (real)0;
        s = q_clip(s, (real)0, (real)1);
        t = tk;
    }
#endif
    *t_out = t;
    if (!(t > tmins[ray] && t < tmaxs[ray])) return 0;   /* a hit past tmax (or before tmin) */
    if (!shade) return 1;
    const size_t wk = wb + (size_t)k;
    real n0 = use_real ? net_real[4 * i + 1] : (real)z[2];
    real n1 = use_real ? net_real[4 * i + 2] : (real)z[3];
    real n2 = use_real ? net_real[4 * i + 3] : (real)z[4];
#if QUERY_NORMAL_REST
    {
        /* J^-T n_rest of voxel k's trilinear map at the rest hit point
         * (nif_cl.windows.rest_to_deformed_normal, the same operations in the same order) */
        const int v = w_voxel[wk];
        real p[3], uvw[3];
        for (int a = 0; a < 3; ++a) {
            const real ra = (real)w_r0[3 * wk + a];
            p[a] = ra + s * ((real)w_r1[3 * wk + a] - ra);
            uvw[a] = q_clip(p[a] * (real)R - (real)occ[4 * v + a], (real)0, (real)1);
        }
        __global const float *C = corners + (size_t)v * 24;
        real J[3][3];
        for (int c = 0; c < 8; ++c) {
            const real fu = (c & 1) ? uvw[0] : 1 - uvw[0];
            const real fv = (c & 2) ? uvw[1] : 1 - uvw[1];
            const real fw = (c & 4) ? uvw[2] : 1 - uvw[2];
            real g[3] = {fv * fw, fu * fw, fu * fv};
            if (!(c & 1)) g[0] = -g[0];
            if (!(c & 2)) g[1] = -g[1];
            if (!(c & 4)) g[2] = -g[2];
            for (int a = 0; a < 3; ++a)
                for (int d = 0; d < 3; ++d) {
                    const real pr = (real)C[3 * c + d] * g[a];
                    J[d][a] = c == 0 ? pr : J[d][a] + pr;
                }
        }
        const real u0 = J[0][0], u1 = J[1][0], u2 = J[2][0];
        const real v0 = J[0][1], v1 = J[1][1], v2 = J[2][1];
        const real x0 = J[0][2], x1 = J[1][2], x2 = J[2][2];
        /* cvw = Jv x Jw, cwu = Jw x Ju, cuv = Ju x Jv */
        const real cvw0 = v1 * x2 - v2 * x1, cvw1 = v2 * x0 - v0 * x2, cvw2 = v0 * x1 - v1 * x0;
        const real cwu0 = x1 * u2 - x2 * u1, cwu1 = x2 * u0 - x0 * u2, cwu2 = x0 * u1 - x1 * u0;
        const real cuv0 = u1 * v2 - u2 * v1, cuv1 = u2 * v0 - u0 * v2, cuv2 = u0 * v1 - u1 * v0;
        const real det = u0 * cvw0 + u1 * cvw1 + u2 * cvw2;
        const real sg = det > (real)0 ? (real)1 : (det < (real)0 ? (real)-1 : (real)0);
        const real m0 = (n0 * cvw0 + n1 * cwu0 + n2 * cuv0) * sg;
        const real m1 = (n0 * cvw1 + n1 * cwu1 + n2 * cuv1) * sg;
        const real m2 = (n0 * cvw2 + n1 * cwu2 + n2 * cuv2) * sg;
        n0 = m0; n1 = m1; n2 = m2;
    }
#endif
    const real nn = REAL_SQRT(n0 * n0 + n1 * n1 + n2 * n2);
    if (nn > (real)0) { n0 = n0 / nn; n1 = n1 / nn; n2 = n2 / nn; }
    else { n0 = 0; n1 = 0; n2 = 0; }
    n_out[0] = n0;
    n_out[1] = n1;
    n_out[2] = n2;
    return 1;
}

/* A hit (or a candidate) into the per-ray arrays T, N, A, M: t, with `shade` the normal,
 * the network's albedo (z[5..7]) and material. */
inline void q_store(const int ray, const real t, const real nrm[3], __global const float *z,
                    const int mat, const int shade, __global real *T, __global real *N,
                    __global float *A, __global int *M)
{
    T[ray] = t;
    if (!shade) return;
    for (int a = 0; a < 3; ++a) {
        N[3 * ray + a] = nrm[a];
        A[3 * ray + a] = z[5 + a];
    }
    M[ray] = mat;
}

/* Window row i's rest points (K slots of r0, r1) and its valid-slot count into ray `ray`'s
 * entries of W (6K floats a ray) and WN. */
inline void q_keep(const int ray, const int i, const int nv, __global const float *w_r0,
                   __global const float *w_r1, __global float *W, __global int *WN)
{
    const size_t wb = (size_t)i * QUERY_K;
    const size_t rb = (size_t)ray * QUERY_K;
    for (int k = 0; k < QUERY_K; ++k)
        for (int a = 0; a < 3; ++a) {
            W[(rb + k) * 6 + a] = w_r0[3 * (wb + k) + a];
            W[(rb + k) * 6 + 3 + a] = w_r1[3 * (wb + k) + a];
        }
    WN[ray] = nv;
}

__kernel void query_decide(const int m, __global const int *w_ray, __global int *next_rows,
                           volatile __global int *counters, __global const int *nonfinite,
                           __global const int *st_i,
                           __global const int *w_voxel, __global const float *w_t0,
                           __global const float *w_t1, __global const float *w_r0,
                           __global const float *w_r1, __global const int *w_n,
                           __global const float *net, const int net_stride,
                           __global const int *net_material,
                           __global const real *net_real, const int use_real,
                           __global const real *tmins, __global const real *tmaxs,
                           const int shade, const int R,
                           __global const float *corners, __global const int *occ,
                           __global uchar *o_hit, __global real *o_t, __global real *o_normal,
                           __global float *o_albedo, __global int *o_material,
                           __global const int *w_pin, __global const int *w_pout,
                           __global int *pr_lab, __global float *pr_best,
                           __global real *cand_t, __global real *cand_n,
                           __global float *cand_alb, __global int *cand_mat,
                           __global float *o_win, __global int *o_wn,
                           __global float *cand_win, __global int *cand_wn)
{
    const int i = get_global_id(0);
    if (i == 0) atomic_add(&counters[3], nonfinite[0]);
    if (i >= m) return;
    const int ray = w_ray[i];
    const int nv = w_n[i];
    __global const float *z = net + (size_t)i * (size_t)net_stride;
    real t, nrm[3] = {0, 0, 0};
    if (z[0] > QUERY_HIT_THRESHOLD) {
        /* decided; a hit past tmax (or before tmin) leaves the ray a miss */
        if (!q_rebuild(i, ray, nv, z, net_real, use_real, w_voxel, w_t0, w_t1, w_r0, w_r1,
                       tmins, tmaxs, shade, R, corners, occ, &t, nrm))
            return;
        o_hit[ray] = 1;
        q_store(ray, t, nrm, z, net_material[i], shade, o_t, o_normal, o_albedo, o_material);
#if QUERY_KEEP_WINDOW
        if (shade) q_keep(ray, i, nv, w_r0, w_r1, o_win, o_wn);
#endif
        return;
    }
#if QUERY_PARITY
    {
        const int pin = w_pin[i], pout = w_pout[i];
        if (pin >= 0) { pr_lab[ray] = pin; pr_best[ray] = -1.0f; }
        if (z[0] > pr_best[ray] &&
            q_rebuild(i, ray, nv, z, net_real, use_real, w_voxel, w_t0, w_t1, w_r0, w_r1,
                      tmins, tmaxs, shade, R, corners, occ, &t, nrm)) {
            pr_best[ray] = z[0];
            q_store(ray, t, nrm, z, net_material[i], shade, cand_t, cand_n, cand_alb, cand_mat);
#if QUERY_KEEP_WINDOW
            if (shade) q_keep(ray, i, nv, w_r0, w_r1, cand_win, cand_wn);
#endif
        }
        if (pout >= 0) {
            const int L = pr_lab[ray];
            if (L >= 0 && L != pout && pr_best[ray] >= 0.0f) {
                /* the run crossed between exterior and interior: decided by its candidate */
                o_hit[ray] = 1;
                o_t[ray] = cand_t[ray];
                if (shade) {
                    for (int a = 0; a < 3; ++a) {
                        o_normal[3 * ray + a] = cand_n[3 * ray + a];
                        o_albedo[3 * ray + a] = cand_alb[3 * ray + a];
                    }
                    o_material[ray] = cand_mat[ray];
#if QUERY_KEEP_WINDOW
                    for (int a = 0; a < 6 * QUERY_K; ++a)
                        o_win[(size_t)ray * 6 * QUERY_K + a] =
                            cand_win[(size_t)ray * 6 * QUERY_K + a];
                    o_wn[ray] = cand_wn[ray];
#endif
                }
                return;
            }
            pr_lab[ray] = -1;
        }
    }
#endif
    if (st_i[5 * ray] != 2) next_rows[atomic_inc(&counters[0])] = ray;
}
