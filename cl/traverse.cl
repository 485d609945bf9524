/* Exit-face traversal of deformed voxels (docs/design.md §6), one ray per work-item: the kernels of
 * nif_cl.traverse.Traverser (the machinery is cl/hexahedron.h, shared with cl/query.cl).
 * OpenCL C 1.2; builds bare.  Float64 twin and the full statement of the rules:
 * nif_cl/reference/traverse.py (the docstring there is the specification; this file
 * implements the same rules in float32).
 *
 * Buffers (B poses, N occupied voxels, M used corners, n rays, S segment slots per ray)
 *   corners  float[B*N*24]   deformed corners of voxel v in pose b at corners + (b*N+v)*24,
 *                            local corner c = dx+2dy+4dz at +3c (shared corners are copies of
 *                            one float32 value, so neighbours see bit-identical vertices)
 *   nbr      int[N*6]        occupied index across face f (0:-x 1:+x 2:-y 3:+y 4:-z 5:+z) or -1
 *   occ      int[N*4]        rest voxel coordinates (x, y, z, 0)
 *   skip     uchar[B*N]      1: voxel treated as empty in pose b (inverted voxels)
 *   nodes    float4[B*2*(2N-1)]  one BVH per pose (layout: cl/bvh.cl); leaves hold
 *                            occupied indices
 *   packed   float4[B*8*(N-1)]   the same trees as 4-wide records (pack_wide), walked by
 *                            trav_closest_wide; with TRAV_BVH_WIDE=0 float4[B*4*(N-1)]
 *                            binary child-box records (pack_nodes), walked by trav_closest
 *   rays     org/dir float[3n] (|dir| = 1), tmin/tmax float[n] (stride 0: one value),
 *            pose int[n] (stride 0: one value)
 * Outputs per ray i, slot k < S at i*S + k: voxel int, t0/t1 float, r0/r1 float[3],
 *   entry/exit char (local face-triangle id 2f+t, -1 = starts/ends inside); per ray: count,
 *   status (1 overflow, 2 step guard, 8 BVH stack overflow), queries, steps, and the resume
 *   state (voxel, entry triangle, t0, r0) of the segment that did not fit.
 *
 * Watertight test: the one of cl/trace.cl and nif_cl/reference/hexahedron.py (Woop, Benthin,
 * Wald 2013; zero edge functions accepted; an exactly-zero float edge function is redone in
 * double where the device has cl_khr_fp64), with the 8 corners of a voxel sheared once and
 * shared by its 12 triangles.  FP contraction is off so shared edges see bit-identical
 * edge functions from both neighbours.
 */
#include "hexahedron.h"

/* ------------------------------------------------------------------ kernels */

/* Boxes of the voxels of pose `pose` (exact min/max of the float32 corners). */
__kernel void voxel_boxes(__global const float *corners, const int N, const int pose,
                          __global float *lowers, __global float *uppers)
{
    const int v = get_global_id(0);
    if (v >= N) return;
    __global const float *p = corners + ((size_t)pose * (size_t)N + (size_t)v) * 24;
    float3 lo = NIF_LD3(0, p), hi = lo;
    for (int c = 1; c < 8; ++c) {
        const float3 q = NIF_LD3(c, p);
        lo = (float3)(NIF_MIN(lo.x, q.x), NIF_MIN(lo.y, q.y), NIF_MIN(lo.z, q.z));
        hi = (float3)(NIF_MAX(hi.x, q.x), NIF_MAX(hi.y, q.y), NIF_MAX(hi.z, q.z));
    }
    NIF_ST3(lo, v, lowers);
    NIF_ST3(hi, v, uppers);
}

/* The child-box records of one pose's BVH (nodes: cl/bvh.cl layout) for trav_closest, into
 * pose `pose`'s part of packed_all: for internal node k < N-1, packed[4k .. 4k+3] = (lo_a, hi_a, lo_b, hi_b) of its children a, b, lo.w = a (internal) or
 * ~primitive (leaf), hi.w = 0. */
__kernel void pack_nodes(__global const float4 *nodes, const int N, const int pose,
                         __global float4 *packed_all)
{
    const int k = get_global_id(0);
    if (k >= N - 1) return;
    __global float4 *packed = packed_all + (size_t)pose * (size_t)(4 * (N - 1));
    const int first_leaf = N - 1;
    const int c[2] = {as_int(nodes[2 * k].w), as_int(nodes[2 * k + 1].w)};
    for (int s = 0; s < 2; ++s) {
        float4 lo = nodes[2 * c[s]], hi = nodes[2 * c[s] + 1];
        lo.w = as_float(c[s] >= first_leaf ? ~as_int(lo.w) : c[s]);
        hi.w = 0.0f;
        packed[4 * k + 2 * s] = lo;
        packed[4 * k + 2 * s + 1] = hi;
    }
}

/* The 4-wide records of one pose's BVH for trav_closest_wide (cl/hexahedron.h), into pose
 * `pose`'s part of wide_all (8 float4 per binary internal node k < N-1): the slots are k's
 * children, an internal child replaced by its two children (so up to 4), their boxes as
 * lo.x, lo.y, lo.z, hi.x, hi.y, hi.z lanes, then their ids (internal index, ~primitive for
 * a leaf, TRAV_WIDE_EMPTY), then a zero pad. */
__kernel void pack_wide(__global const float4 *nodes, const int N, const int pose,
                        __global float4 *wide_all)
{
    const int k = get_global_id(0);
    if (k >= N - 1) return;
    __global float4 *w = wide_all + (size_t)pose * (size_t)(8 * (N - 1)) + 8 * (size_t)k;
    const int first_leaf = N - 1;
    int slot[4];
    int ns = 0;
    for (int s = 0; s < 2; ++s) {
        const int g = as_int(nodes[2 * k + s].w);
        if (g < first_leaf) {
            slot[ns++] = as_int(nodes[2 * g].w);
            slot[ns++] = as_int(nodes[2 * g + 1].w);
        } else {
            slot[ns++] = g;
        }
    }
    float lx[4], ly[4], lz[4], hx[4], hy[4], hz[4];
    int id[4];
    for (int j = 0; j < 4; ++j) {
        if (j < ns) {
            const int g = slot[j];
            const float4 lo = nodes[2 * g], hi = nodes[2 * g + 1];
            lx[j] = lo.x; ly[j] = lo.y; lz[j] = lo.z;
            hx[j] = hi.x; hy[j] = hi.y; hz[j] = hi.z;
            id[j] = g >= first_leaf ? ~as_int(lo.w) : g;
        } else {
            lx[j] = ly[j] = lz[j] = hx[j] = hy[j] = hz[j] = 0.0f;
            id[j] = TRAV_WIDE_EMPTY;
        }
    }
    w[0] = (float4)(lx[0], lx[1], lx[2], lx[3]);
    w[1] = (float4)(ly[0], ly[1], ly[2], ly[3]);
    w[2] = (float4)(lz[0], lz[1], lz[2], lz[3]);
    w[3] = (float4)(hx[0], hx[1], hx[2], hx[3]);
    w[4] = (float4)(hy[0], hy[1], hy[2], hy[3]);
    w[5] = (float4)(hz[0], hz[1], hz[2], hz[3]);
    w[6] = as_float4((int4)(id[0], id[1], id[2], id[3]));
    w[7] = (float4)(0.0f);
}

__kernel void traverse(const int nrays, const int S, const int max_steps, const int N,
                       const int R, __global const float *corners, __global const int *nbr, __global const int *occ,
                       __global const uchar *skip, __global const float4 *nodes,
                       __global const float4 *packed,
                       __global const float *origins, __global const float *dirs,
                       __global const float *tmins, const int tmin_stride,
                       __global const float *tmaxs, const int tmax_stride,
                       __global const int *poses, const int pose_stride,
                       const int use_state,
                       __global const int *in_sv, __global const int *in_st,
                       __global const float *in_stt, __global const float *in_sr,
                       __global int *o_voxel, __global float *o_t0, __global float *o_t1,
                       __global float *o_r0, __global float *o_r1,
                       __global char *o_entry, __global char *o_exit,
                       __global int *o_count, __global int *o_status,
                       __global int *o_nq, __global int *o_ns,
                       __global int *o_sv, __global int *o_st, __global float *o_stt,
                       __global float *o_sr,
                       __global float *qlog, const int qcap)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const float h = 1.0f / (float)R;
    const int pose = poses[i * pose_stride];
    __global const float *cb = corners + (size_t)pose * (size_t)N * 24;
    __global const uchar *sb = skip + (size_t)pose * (size_t)N;
    __global const float4 *nb = nodes + (size_t)pose * (size_t)(2 * (2 * N - 1));
    __global const float4 *pb = packed + (size_t)pose * (size_t)(TRAV_PACK_STRIDE * (N - 1));
    const float tmin = tmins[i * tmin_stride];
    const float tmax = tmaxs[i * tmax_stride];
    const TRay r = trav_setup(NIF_LD3(i, origins), NIF_LD3(i, dirs), tmax);

    TState s;
    trav_state_start(&s, tmin);
    if (use_state) {
        s.cv = in_sv[i];
        if (s.cv < 0) {
            s.phase = 2;
        } else {
            s.phase = 1;
            s.ce = in_st[i];
            s.ct0 = in_stt[i];
            s.cr = NIF_LD3(i, in_sr);
        }
    }
    int count = 0;
    int sv = -1, st = -1;
    float stt = 0.0f;
    float3 sr = (float3)(0.0f);
    const size_t base = (size_t)i * (size_t)S;
    TSeg sg;
    while (trav_next(&s, &sg, &r, tmax, h, max_steps, N, cb, sb, nb, pb, nbr, occ, qlog,
                     (size_t)i * qcap, qcap)) {
        if (count >= S) {
            /* the segment that does not fit is the resume state */
            s.status |= TRAV_OVERFLOW;
            sv = sg.voxel; st = sg.entry; stt = sg.t0; sr = sg.r0;
            break;
        }
        const size_t k = base + (size_t)count;
        o_voxel[k] = sg.voxel;
        o_t0[k] = sg.t0;
        o_t1[k] = sg.t1;
        NIF_ST3(sg.r0, k, o_r0);
        NIF_ST3(sg.r1, k, o_r1);
        o_entry[k] = (char)sg.entry;
        o_exit[k] = (char)sg.exit;
        ++count;
    }
    int status = s.status;
    if (s.bst) status |= TRAV_STACK;
    o_count[i] = count;
    o_status[i] = status;
    o_nq[i] = s.nq;
    o_ns[i] = s.steps;
    o_sv[i] = sv;
    o_st[i] = st;
    o_stt[i] = stt;
    NIF_ST3(sr, i, o_sr);
}

/* The BVH queries a traversal made (cursors logged in qlog), and nothing else: for the
 * benchmark's split of the traversal time.  checksum[i] = sum of the found voxel ids + 1. */
__kernel void replay_queries(const int nrays, const int N,
                             __global const float *corners, __global const uchar *skip, __global const float4 *nodes,
                             __global const float4 *packed,
                             __global const float *origins, __global const float *dirs,
                             __global const float *tmaxs, const int tmax_stride,
                             __global const int *poses, const int pose_stride,
                             __global const int *nq, __global const float *qlog,
                             const int qcap, __global int *checksum)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const int pose = poses[i * pose_stride];
    __global const float *cb = corners + (size_t)pose * (size_t)N * 24;
    __global const uchar *sb = skip + (size_t)pose * (size_t)N;
    __global const float4 *nb = nodes + (size_t)pose * (size_t)(2 * (2 * N - 1));
    __global const float4 *pb = packed + (size_t)pose * (size_t)(TRAV_PACK_STRIDE * (N - 1));
    const TRay r = trav_setup(NIF_LD3(i, origins), NIF_LD3(i, dirs), tmaxs[i * tmax_stride]);
    const int m = nq[i] < qcap ? nq[i] : qcap;
    int sum = 0, bst = 0;
    for (int k = 0; k < m; ++k) {
        QHit qh;
        trav_query(&r, qlog[(size_t)i * qcap + k], nb, pb, N, cb, sb, &qh, &bst);
        sum += qh.voxel + 1;
    }
    checksum[i] = sum;
}
