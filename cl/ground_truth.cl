/* Linearized ground truth along traversal segments (docs/design.md §7-8), one ray per work-item.
 * OpenCL C 1.2; builds bare.  Float64 twin and the rules: nif_cl/reference/ground_truth.py.
 *
 * Buffers (n rays with S slots, N occupied voxels, B poses, F mesh triangles)
 *   voxel int[n*S], t0/t1 float[n*S], r0/r1 float[3*n*S], count int[n]   (cl/traverse.cl)
 *   pose int[n] (stride 0: one value), wstart int[n] (stride 0: one value), K
 *   vcorners float[B*N*24]  deformed corners per voxel and pose (cl/traverse.cl layout)
 *   occ int4[N]             rest voxel coordinates
 *   offs int[N+1]           CSR offsets of the voxels' triangle lists
 *   ctris float4[3*nnz]     the listed triangles' rest vertices in CSR order
 *   ctid int[nnz]           their triangle ids
 *   cbox uchar8[nnz]        each listed triangle's box clipped to its voxel, in voxel-local
 *                           units quantized outward (nif_cl/ground_truth.py, _clipped_boxes):
 *                           lo = q/GT_QSCALE - GT_QOFF, hi likewise, s0..s2 lo xyz, s3..s5 hi
 *   faces int[3F], verts float[3V], vnorm float[3V], material int[F]
 * Outputs per ray: hit uchar, k int (relative to the window, -1), s float, tri int, bary
 *   float[3], t/D/D_rest float, n_rest/n_def float[3], mat int.
 */
#pragma OPENCL FP_CONTRACT OFF

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define WT_HAVE_FP64 1
#endif

#ifndef GT_CHORD_SLACK
#define GT_CHORD_SLACK 1e-6f   /* rest-cube units: see reference.ground_truth.CHORD_SLACK */
#endif

#ifndef GT_QSCALE
#define GT_QSCALE 192.0f       /* must match ground_truth.py: QSCALE */
#endif
#ifndef GT_QOFF
#define GT_QOFF 0.0625f        /* must match ground_truth.py: QOFF */
#endif
/* extra margin of the box cull, voxel-local units (h/256): far above float32 rounding of the
 * local chord coordinates (~1e-6) and of the watertight test's hit point */
#define GT_QMARGIN 0.00390625f

/* NIF_ABS, NIF_MIN, NIF_MAX, NIF_CLAMP01, NIF_LD3 (plain scalar loads: vload3 is a call on
 * PoCL 3.0; same values), NIF_INLINE */
#include "common.h"

#define WT_INLINE NIF_INLINE
#include "watertight.h"

__kernel void ground_truth(const int nrays, const int S, const int N, const int R,
                           __global const int *voxel, __global const float *t0s,
                           __global const float *t1s, __global const float *r0s,
                           __global const float *r1s, __global const int *count,
                           __global const int *poses, const int pose_stride,
                           __global const int *wstart, const int ws_stride, const int K,
                           __global const float *vcorners, __global const int *occ,
                           __global const int *offs, __global const float4 *ctris,
                           __global const int *ctid, __global const uchar8 *cbox,
                           __global const int *faces,
                           __global const float *verts, __global const float *vnorm,
                           __global const int *material,
                           __global uchar *o_hit, __global int *o_k, __global float *o_s,
                           __global int *o_tri, __global float *o_bary, __global float *o_t,
                           __global float *o_D, __global float *o_Dr,
                           __global float *o_nr, __global float *o_nd, __global int *o_mat)
{
    const int i = get_global_id(0);
    if (i >= nrays) return;
    const size_t base = (size_t)i * (size_t)S;
    const int ws = wstart[i * ws_stride];
    int kend = count[i];
    if (K > 0 && ws + K < kend) kend = ws + K;
    float drest = 0.0f;
    int found = 0, hk = -1, htri = -1, hslot = -1, hv = -1;
    float hs = INFINITY, hu = 0.0f, hvv = 0.0f, hw = 0.0f, hL = 0.0f;
    for (int k = ws; k < kend && !found; ++k) {
        const size_t sl = base + (size_t)k;
        const int v = voxel[sl];
        const float3 a = NIF_LD3(sl, r0s), b = NIF_LD3(sl, r1s);
        const float3 dv = b - a;
        const float L = length(dv);
        if (L > 0.0f) {
            const WtRay r = wt_setup(a, dv);
            const float sl0 = -GT_CHORD_SLACK / L, sl1 = 1.0f + GT_CHORD_SLACK / L;
            /* the chord in voxel-local units (x R - voxel), for the box cull; a tiny
             * direction component gets a tiny finite inverse of its sign, so the slab test
             * never forms 0 * inf (the line moves by < 1e-20: nothing) */
            const int4 vx = (int4)(occ[4 * v], occ[4 * v + 1], occ[4 * v + 2], 0);
            const float Rf = (float)R;
            const float3 la = (float3)(a.x * Rf - (float)vx.x, a.y * Rf - (float)vx.y,
                                       a.z * Rf - (float)vx.z);
            const float3 ld = dv * Rf;
            const float3 ldd = (float3)(NIF_ABS(ld.x) >= 1e-20f ? ld.x : (ld.x < 0.0f ? -1e-20f : 1e-20f),
                                        NIF_ABS(ld.y) >= 1e-20f ? ld.y : (ld.y < 0.0f ? -1e-20f : 1e-20f),
                                        NIF_ABS(ld.z) >= 1e-20f ? ld.z : (ld.z < 0.0f ? -1e-20f : 1e-20f));
            const float3 inv = (float3)(1.0f) / ldd;
            const float3 org = -la * inv;      /* s at local coordinate x: x * inv + org */
            const float qs = 1.0f / GT_QSCALE;
            const int e = offs[v + 1];
            for (int c = offs[v]; c < e; ++c) {
                /* exact cull: the chord (s in [sl0, sl1]) misses the triangle's clipped box
                 * grown by GT_QMARGIN, so the triangle cannot be hit there */
                const uchar8 q = cbox[c];
                const float3 blo = (float3)((float)q.s0, (float)q.s1, (float)q.s2) * qs - (GT_QOFF + GT_QMARGIN);
                const float3 bhi = (float3)((float)q.s3, (float)q.s4, (float)q.s5) * qs - (GT_QOFF - GT_QMARGIN);
                const float3 s_a = blo * inv + org, s_b = bhi * inv + org;
                const float3 s_n = (float3)(NIF_MIN(s_a.x, s_b.x), NIF_MIN(s_a.y, s_b.y), NIF_MIN(s_a.z, s_b.z));
                const float3 s_f = (float3)(NIF_MAX(s_a.x, s_b.x), NIF_MAX(s_a.y, s_b.y), NIF_MAX(s_a.z, s_b.z));
                const float s_in = NIF_MAX(NIF_MAX(NIF_MAX(s_n.x, s_n.y), s_n.z), sl0);
                const float s_out = NIF_MIN(NIF_MIN(NIF_MIN(s_f.x, s_f.y), s_f.z), sl1);
                if (s_in > s_out) continue;
                float bu, bv, bw;
                const float s = wt_triangle(&r, ctris[3 * c].xyz, ctris[3 * c + 1].xyz,
                                       ctris[3 * c + 2].xyz, &bu, &bv, &bw);
                if (s >= sl0 && s <= sl1 && s < hs) {
                    hs = s; hu = bu; hvv = bv; hw = bw; htri = ctid[c];
                }
            }
            if (htri >= 0) {
                found = 1; hk = k - ws; hslot = k; hv = v; hL = L;
                hs = NIF_CLAMP01(hs);
                break;
            }
        }
        drest += L;
    }
    o_hit[i] = (uchar)found;
    o_k[i] = hk;
    o_tri[i] = htri;
    if (!found) {
        o_s[i] = INFINITY; o_t[i] = INFINITY; o_D[i] = INFINITY; o_Dr[i] = INFINITY;
        vstore3((float3)(0.0f), i, o_bary);
        vstore3((float3)(0.0f), i, o_nr);
        vstore3((float3)(0.0f), i, o_nd);
        o_mat[i] = -1;
        return;
    }
    const size_t sl = base + (size_t)hslot;
    const float ta = t0s[sl], tb = t1s[sl];
    const float t = ta + hs * (tb - ta);
    o_s[i] = hs;
    o_t[i] = t;
    o_D[i] = t - t0s[base + (size_t)ws];
    o_Dr[i] = drest + hs * hL;
    vstore3((float3)(hu, hvv, hw), i, o_bary);
    o_mat[i] = material[htri];
    /* shading normal */
    const int3 f = vload3(htri, faces);
    float3 nr = hu * vload3(f.x, vnorm) + hvv * vload3(f.y, vnorm) + hw * vload3(f.z, vnorm);
    if (!(dot(nr, nr) > 0.0f)) {
        const float3 p0 = vload3(f.x, verts);
        nr = cross(vload3(f.y, verts) - p0, vload3(f.z, verts) - p0);
    }
    nr = normalize(nr);
    vstore3(nr, i, o_nr);
    /* deformed normal: J^{-T} n via the cofactors of the trilinear Jacobian */
    const float3 ra = NIF_LD3(sl, r0s), rb = NIF_LD3(sl, r1s);
    const float3 p = ra + hs * (rb - ra);
    const int4 vx = vload4(hv, occ);
    const float u = NIF_CLAMP01(p.x * (float)R - (float)vx.x);
    const float v = NIF_CLAMP01(p.y * (float)R - (float)vx.y);
    const float w = NIF_CLAMP01(p.z * (float)R - (float)vx.z);
    const int pose = poses[i * pose_stride];
    __global const float *P = vcorners + ((size_t)pose * (size_t)N + (size_t)hv) * 24;
    float3 Ju = (float3)(0.0f), Jv = (float3)(0.0f), Jw = (float3)(0.0f);
    for (int c = 0; c < 8; ++c) {
        const float3 X = vload3(c, P);
        const float fu = (c & 1) ? u : 1.0f - u;
        const float fv = (c & 2) ? v : 1.0f - v;
        const float fw = (c & 4) ? w : 1.0f - w;
        Ju += (((c & 1) ? 1.0f : -1.0f) * fv * fw) * X;
        Jv += (fu * ((c & 2) ? 1.0f : -1.0f) * fw) * X;
        Jw += (fu * fv * ((c & 4) ? 1.0f : -1.0f)) * X;
    }
    const float3 cvw = cross(Jv, Jw), cwu = cross(Jw, Ju), cuv = cross(Ju, Jv);
    const float detJ = dot(Ju, cvw);
    float3 m = nr.x * cvw + nr.y * cwu + nr.z * cuv;
    if (detJ < 0.0f) m = -m;
    vstore3(normalize(m), i, o_nd);
}
