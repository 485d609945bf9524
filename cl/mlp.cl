/* Fused MLP of nif_cl: inference, and the fused training step (forward + multi-task loss +
 * backward + per-work-group weight-gradient reduction).  OpenCL C 1.2, no extensions.
 * Float64 twin: nif_cl/reference/mlp.py and nif_cl/reference/loss.py; host glue:
 * nif_cl/network.py (NetworkConfig, Network) and nif_cl/loss.py (LossConfig, Loss).  The
 * loss itself (its LOSS_* defines, the good-sample test, loss16) is in cl/loss.h.
 *
 * Network: n_in -> W (ReLU) x H -> n_out = 8 + M, no activation on the last layer; the
 * heads act on it.  Output columns (raw z_out): 0 occlusion logit, 1 distance, 2-4 normal,
 * 5-7 albedo, 8.. M material logits.
 *
 * Stored parameter block (floats from `off` inside the one flat `params` buffer; any
 * offset, no alignment needed):
 *   layer 0 weights (N_IN, W) row-major             z0  = x   @ W0
 *   hidden l=1..H-1 (W, W) row-major                z_l = h_l @ W_l
 *   output (N_OUT, W) row-major (stored transposed) z_out = h_H @ Wout^T
 *   [MLP_HAS_BIAS] hidden biases (H, W), output bias (N_OUT)
 *
 * mlp_pack first copies the block into `packed`, a scratch buffer whose layout the kernels
 * like (every row 64-byte aligned, the output layer as (W, N_OUT_PAD) with zero columns,
 * zero biases without MLP_HAS_BIAS, and for training the transposed copies used by the
 * backward pass).  The hot loops load float16 through aligned pointers: this PoCL (3.0)
 * does not inline vload16/vstore16/select/fma (README, "Measurements behind design choices").
 *
 * Every work-item of mlp_infer computes MLP_ROWS samples with float16 accumulators (one
 * float16 per 16 outputs; each weight load feeds MLP_ROWS FMAs).  The training kernel keeps
 * a tile of MLP_TILE samples in local memory and runs four phases per tile: A forward
 * (MLP_TROWS samples per work-item), B the loss, 16 samples at a time on float16 lanes
 * (PoCL's vector exp/log are far cheaper per element than the scalar ones), C backward
 * (per work-item), D weight gradients (a work-item owns MLP_GR whole rows of a matrix at a
 * time), accumulated per work-group in its own slice of `partial`; mlp_reduce sums the
 * slices in a fixed order (deterministic, no float atomics).  Helpers that hold float16
 * values are always_inline: out of line, this LLVM splits their float16 ops into 256-bit
 * halves (the CPU's preferred vector width), halving the FMA rate.  Write a*b+c, not
 * fma()/mad().
 *
 * Step order for training (all enqueued, one sync at the end, if any):
 *   mlp_pack     (PK_TRAIN items) aligned/padded/transposed weight copies -> packed
 *   mlp_prepare  (1 work-group)   loss normalizers, zero flags
 *   mlp_train    (G work-groups)  forward, loss, backward, per-group partial gradients
 *   mlp_reduce   (N_PARAMS items) sum of the partial gradients -> grads
 *   mlp_finalize (1 work-item)    task means, total, s_i gradients, flags -> loss_out
 */
#include "common.h"

#ifndef MLP_N_IN
#define MLP_N_IN 32
#endif
#ifndef MLP_W
#define MLP_W 64
#endif
#ifndef MLP_H
#define MLP_H 2
#endif
#ifndef MLP_M
#define MLP_M 1
#endif
#ifndef MLP_HAS_BIAS
#define MLP_HAS_BIAS 0
#endif
/* distance head: 0 relu(z), 1 MLP_MAX_DIST * sigmoid(z) */
#ifndef MLP_DIST_ACT
#define MLP_DIST_ACT 0
#endif
#ifndef MLP_MAX_DIST
#define MLP_MAX_DIST 1.7320508f
#endif
#ifndef MLP_ROWS
#define MLP_ROWS 1
#endif
/* training: MLP_WG work-items per group, MLP_TROWS samples each */
#ifndef MLP_WG
#define MLP_WG 32
#endif
#ifndef MLP_TROWS
#define MLP_TROWS 2
#endif
#define MLP_TILE (MLP_WG * MLP_TROWS)

#if (MLP_W % 16) != 0 || MLP_W < 16
#error "MLP_W must be a positive multiple of 16"
#endif
#if MLP_H < 1
#error "MLP_H must be >= 1"
#endif
#if MLP_M < 1
#error "MLP_M must be >= 1"
#endif
#if MLP_N_IN < 1
#error "MLP_N_IN must be >= 1"
#endif


#define NV (MLP_W / 16)
#define N_OUT (8 + MLP_M)
#define N_OUT_PAD (((N_OUT + 15) / 16) * 16)
#define NVO (N_OUT_PAD / 16)
#define N_IN_PAD (((MLP_N_IN + 15) / 16) * 16)
#define NVI (N_IN_PAD / 16)

/* stored layout */
#define OFF_WL(l) (MLP_N_IN * MLP_W + ((l) - 1) * MLP_W * MLP_W)
#define OFF_WOUT (MLP_N_IN * MLP_W + (MLP_H - 1) * MLP_W * MLP_W)
#define N_WEIGHTS (OFF_WOUT + N_OUT * MLP_W)
#define OFF_B(l) (N_WEIGHTS + (l) * MLP_W)
#define OFF_BOUT (N_WEIGHTS + MLP_H * MLP_W)
#if MLP_HAS_BIAS
#define N_PARAMS (N_WEIGHTS + MLP_H * MLP_W + N_OUT)
#else
#define N_PARAMS N_WEIGHTS
#endif

/* packed layout (floats; every offset a multiple of 16) */
#define PK_WL(l) (MLP_N_IN * MLP_W + ((l) - 1) * MLP_W * MLP_W)   /* l = 1 .. H-1; W0 at 0 */
#define PK_WO (MLP_N_IN * MLP_W + (MLP_H - 1) * MLP_W * MLP_W)  /* (W, N_OUT_PAD) */
#define PK_B(l) (PK_WO + MLP_W * N_OUT_PAD + (l) * MLP_W)        /* (W) each */
#define PK_BO (PK_B(MLP_H))                                      /* (N_OUT_PAD) */
#define PK_INFER (PK_BO + N_OUT_PAD)
#define PK_WOS (PK_INFER)                                        /* (N_OUT, W) stored form */
#define PK_W0T (PK_WOS + N_OUT * MLP_W)                          /* (W, N_IN_PAD) */
#define PK_WLT(l) (PK_W0T + MLP_W * N_IN_PAD + ((l) - 1) * MLP_W * MLP_W) /* l = 1 .. H-1 */
#define PK_TRAIN (PK_WLT(MLP_H))

/* entries per sample in the per-sample loss scratch and per group in partial_loss */
#define LS_N 8

typedef float16 V16;

/* No builtin calls in these: see the header. */
inline int fin(const float x) { return !NIF_NONFINITE_BITS(as_uint(x)); }
inline V16 relu16(const V16 v) { return as_float16(as_int16(v) & (v > (V16)(0.0f))); }
inline V16 mask16(const V16 d, const V16 h) { return as_float16(as_int16(d) & (h > (V16)(0.0f))); }
inline float sigm(const float z) { return 1.0f / (1.0f + exp(-z)); }

typedef union { V16 v[NV]; float f[MLP_W]; } RowW;
typedef union { V16 v[NVO]; float f[N_OUT_PAD]; } RowO;
typedef union { V16 v[NVI]; float f[N_IN_PAD]; } RowI;

/* --------------------------------------------------------------------------- packing */

/* packed[e] for e < n_pack (PK_INFER for inference, PK_TRAIN for training). */
__kernel void mlp_pack(__global const float *params, const int off, __global float *packed,
                       const int n_pack)
{
    const int e = get_global_id(0);
    if (e >= n_pack) return;
    const __global float *P = params + off;
    float v = 0.0f;
    if (e < PK_WO) {
        v = P[e];  /* W0 and the hidden layers: same layout */
    } else if (e < PK_B(0)) {
        const int u = e - PK_WO, k = u / N_OUT_PAD, j = u - k * N_OUT_PAD;
        v = j < N_OUT ? P[OFF_WOUT + j * MLP_W + k] : 0.0f;
    } else if (e < PK_BO) {
#if MLP_HAS_BIAS
        v = P[OFF_B(0) + (e - PK_B(0))];
#endif
    } else if (e < PK_INFER) {
#if MLP_HAS_BIAS
        const int j = e - PK_BO;
        v = j < N_OUT ? P[OFF_BOUT + j] : 0.0f;
#endif
    } else if (e < PK_W0T) {
        v = P[OFF_WOUT + (e - PK_WOS)];
    } else if (e < PK_WLT(1)) {
        const int u = e - PK_W0T, j = u / N_IN_PAD, k = u - j * N_IN_PAD;
        v = k < MLP_N_IN ? P[k * MLP_W + j] : 0.0f;
    } else {
        const int u = e - PK_WLT(1);
        const int l = 1 + u / (MLP_W * MLP_W);
        const int rem = u - (l - 1) * MLP_W * MLP_W;
        const int j = rem / MLP_W, k = rem - j * MLP_W;
        v = P[OFF_WL(l) + k * MLP_W + j];
    }
    packed[e] = v;
}

/* --------------------------------------------------------------------------- inference */

/* outputs (n, 8+M): p(hit), distance, normal (unit; zero stays zero), albedo, M logits;
 * material (n,) argmax (first maximum).  A sample whose layer-0 pre-activation is not
 * finite (a NaN/Inf input, or overflow) gets NaN outputs, material -1, and is counted in
 * nonfinite[0].  `packed` from mlp_pack (PK_INFER floats). */
__kernel void mlp_infer(__global const float *packed,
                        __global const float *inputs, const int stride, const int n,
                        __global float *out, __global int *material,
                        volatile __global int *nonfinite)
{
    const int s0 = (int)get_global_id(0) * MLP_ROWS;
    if (s0 >= n) return;
    const __global V16 *PV = (const __global V16 *)packed;
    const __global float *xr[MLP_ROWS];
    for (int r = 0; r < MLP_ROWS; ++r)
        xr[r] = inputs + (size_t)(s0 + r < n ? s0 + r : n - 1) * (size_t)stride;

    RowW h[MLP_ROWS];
    V16 acc[MLP_ROWS][NV];
    int bad[MLP_ROWS];

    /* layer 0 */
#pragma unroll
    for (int r = 0; r < MLP_ROWS; ++r)
#pragma unroll
        for (int v = 0; v < NV; ++v)
#if MLP_HAS_BIAS
            acc[r][v] = PV[PK_B(0) / 16 + v];
#else
            acc[r][v] = (V16)(0.0f);
#endif
    for (int k = 0; k < MLP_N_IN; ++k) {
        const __global V16 *wr = PV + k * NV;
        V16 wv[NV];
#pragma unroll
        for (int v = 0; v < NV; ++v) wv[v] = wr[v];
#pragma unroll
        for (int r = 0; r < MLP_ROWS; ++r) {
            const float xk = xr[r][k];
#pragma unroll
            for (int v = 0; v < NV; ++v) acc[r][v] = xk * wv[v] + acc[r][v];
        }
    }
#pragma unroll
    for (int r = 0; r < MLP_ROWS; ++r) {
        bad[r] = !fin(acc[r][0].s0);
#pragma unroll
        for (int v = 0; v < NV; ++v) h[r].v[v] = relu16(acc[r][v]);
    }
    /* hidden layers */
    for (int l = 1; l < MLP_H; ++l) {
        const __global V16 *Wl = PV + PK_WL(l) / 16;
#pragma unroll
        for (int r = 0; r < MLP_ROWS; ++r)
#pragma unroll
            for (int v = 0; v < NV; ++v)
#if MLP_HAS_BIAS
                acc[r][v] = PV[PK_B(l) / 16 + v];
#else
                acc[r][v] = (V16)(0.0f);
#endif
        for (int k = 0; k < MLP_W; ++k) {
            const __global V16 *wr = Wl + k * NV;
            V16 wv[NV];
#pragma unroll
            for (int v = 0; v < NV; ++v) wv[v] = wr[v];
#pragma unroll
            for (int r = 0; r < MLP_ROWS; ++r) {
                const float hk = h[r].f[k];
#pragma unroll
                for (int v = 0; v < NV; ++v) acc[r][v] = hk * wv[v] + acc[r][v];
            }
        }
#pragma unroll
        for (int r = 0; r < MLP_ROWS; ++r)
#pragma unroll
            for (int v = 0; v < NV; ++v) h[r].v[v] = relu16(acc[r][v]);
    }
    /* output layer */
    RowO z[MLP_ROWS];
#pragma unroll
    for (int r = 0; r < MLP_ROWS; ++r)
#pragma unroll
        for (int v = 0; v < NVO; ++v)
#if MLP_HAS_BIAS
            z[r].v[v] = PV[PK_BO / 16 + v];
#else
            z[r].v[v] = (V16)(0.0f);
#endif
    {
        const __global V16 *Wo = PV + PK_WO / 16;
        for (int k = 0; k < MLP_W; ++k) {
#pragma unroll
            for (int r = 0; r < MLP_ROWS; ++r) {
                const float hk = h[r].f[k];
#pragma unroll
                for (int v = 0; v < NVO; ++v) z[r].v[v] = hk * Wo[k * NVO + v] + z[r].v[v];
            }
        }
    }
    /* heads */
    for (int r = 0; r < MLP_ROWS; ++r) {
        const int s = s0 + r;
        if (s >= n) break;
        const float *zz = z[r].f;
        __global float *o = out + (size_t)s * N_OUT;
        if (bad[r]) {
            for (int j = 0; j < N_OUT; ++j) o[j] = NAN;
            material[s] = -1;
            atomic_inc(nonfinite);
            continue;
        }
        o[0] = sigm(zz[0]);
#if MLP_DIST_ACT == 0
        o[1] = zz[1] > 0.0f ? zz[1] : 0.0f;
#else
        o[1] = MLP_MAX_DIST * sigm(zz[1]);
#endif
        const float nn = zz[2] * zz[2] + zz[3] * zz[3] + zz[4] * zz[4];
        const float inv = 1.0f / sqrt(nn > 1e-20f ? nn : 1e-20f);
        o[2] = zz[2] * inv;
        o[3] = zz[3] * inv;
        o[4] = zz[4] * inv;
        o[5] = sigm(zz[5]);
        o[6] = sigm(zz[6]);
        o[7] = sigm(zz[7]);
        int best = 0;
        float bz = zz[8];
        o[8] = zz[8];
        for (int j = 1; j < MLP_M; ++j) {
            o[8 + j] = zz[8 + j];
            if (zz[8 + j] > bz) { bz = zz[8 + j]; best = j; }
        }
        material[s] = best;
    }
}

/* --------------------------------------------------------------------------- loss */

/* The loss terms (LOSS_* defines, fixed_w, task_kind, sample_ok, the float16 mask helpers
 * and loss16): cl/loss.h. */
#include "loss.h"

/* --------------------------------------------------------------------------- training */

/* One work-group: the loss normalizers coef[0..4] = lambda_i / count_i (0 for a task
 * without counted samples), coef[5] = sum_w, coef[6] = sum_w_hit, and zeroed flags.
 * `red` holds 2 * local_size floats. */
__kernel void mlp_prepare(__global const float *params, const int off_loss,
                          __global const float *inputs, const int stride,
                          __global const float *targets, __global const int *labels,
                          __global const float *weights, const int has_weights, const int n,
                          __global float *coef, __global int *flags, __local float *red)
{
    const int lid = get_local_id(0);
    const int lsz = get_local_size(0);
    const int chunk = (n + lsz - 1) / lsz;
    const int s0 = lid * chunk;
    const int s1 = s0 + chunk < n ? s0 + chunk : n;
    float sw = 0.0f, swh = 0.0f;
    for (int s = s0; s < s1; ++s) {
        const float w = has_weights ? weights[s] : 1.0f;
        int hit;
        const int ok = sample_ok(inputs + (size_t)s * (size_t)stride, targets + (size_t)s * 8,
                                 labels[s], w, &hit);
        if (ok) {
            sw += w;
            if (hit) swh += w;
        }
    }
    red[lid] = sw;
    red[lsz + lid] = swh;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        float a = 0.0f, b = 0.0f;
        for (int i = 0; i < lsz; ++i) {
            a += red[i];
            b += red[lsz + i];
        }
        for (int i = 0; i < 5; ++i) {
            const float cnt = i == 0 ? a : b;
#if LOSS_WEIGHTING == 0 && LOSS_EXTRAS
            const float lam = task_prio(i) * (task_kind(i) * exp(-fmax(params[off_loss + i],
                                                                        task_smin(i))));
#elif LOSS_WEIGHTING == 0
            const float lam = task_kind(i) * exp(-params[off_loss + i]);
#else
            const float lam = fixed_w(i);
#endif
            coef[i] = cnt > 0.0f ? lam / cnt : 0.0f;
        }
        coef[5] = a;
        coef[6] = b;
        coef[7] = 0.0f;
        for (int i = 0; i < 4; ++i) flags[i] = 0;
    }
}

/* Phase A of a tile: load, check and forward the MLP_TROWS samples of work-item `lid`
 * (tile rows sl = lid*MLP_TROWS + r).  Writes A0 (inputs), AH (hidden activations
 * h_1..h_H), ZT (z_out, transposed), TT (targets, transposed, zero where unused),
 * WL (weight; 0 for bad or absent rows), HM (1 on good hits), LB (label; 0 where unused),
 * LS[5] (1 on a bad sample).  Rows >= ns (past the batch end) and bad samples are computed
 * on zero inputs with weight 0, so their gradients and d_inputs rows are exactly 0. */
__attribute__((always_inline)) inline void tile_forward(
    const int lid, const int ns, const int base, const __global V16 *PV,
    const __global float *inputs, const int stride, const __global float *targets,
    const __global int *labels, const __global float *weights, const int has_weights,
    __local float *A0, __local V16 *AH, __local float *ZT, __local float *TT,
    __local float *WL, __local float *HM, __local int *LB, __local float *LS)
{
    for (int r = 0; r < MLP_TROWS; ++r) {
        const int sl = lid * MLP_TROWS + r;
        __local float *a0 = A0 + sl * MLP_N_IN;
        int ok = 0, hit = 0;
        if (sl < ns) {
            const int s = base + sl;
            const __global float *x = inputs + (size_t)s * (size_t)stride;
            const __global float *tg = targets + (size_t)s * 8;
            const int lab = labels[s];
            const float w = has_weights ? weights[s] : 1.0f;
            ok = sample_ok(x, tg, lab, w, &hit);
            if (ok) {
                for (int k = 0; k < MLP_N_IN; ++k) a0[k] = x[k];
                for (int c = 0; c < 8; ++c) TT[c * MLP_TILE + sl] = (hit || c == 0) ? tg[c] : 0.0f;
                WL[sl] = w;
                HM[sl] = hit ? 1.0f : 0.0f;
                LB[sl] = hit ? lab : 0;
            }
            LS[5 * MLP_TILE + sl] = ok ? 0.0f : 1.0f;
        } else {
            LS[5 * MLP_TILE + sl] = 0.0f;
        }
        if (!ok) {
            for (int k = 0; k < MLP_N_IN; ++k) a0[k] = 0.0f;
            for (int c = 0; c < 8; ++c) TT[c * MLP_TILE + sl] = 0.0f;
            WL[sl] = 0.0f;
            HM[sl] = 0.0f;
            LB[sl] = 0;
        }
    }

    V16 acc[MLP_TROWS][NV];
#pragma unroll
    for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
        for (int v = 0; v < NV; ++v)
#if MLP_HAS_BIAS
            acc[r][v] = PV[PK_B(0) / 16 + v];
#else
            acc[r][v] = (V16)(0.0f);
#endif
    {
        __local const float *a0 = A0 + lid * MLP_TROWS * MLP_N_IN;
        for (int k = 0; k < MLP_N_IN; ++k) {
            const __global V16 *wr = PV + k * NV;
            V16 wv[NV];
#pragma unroll
            for (int v = 0; v < NV; ++v) wv[v] = wr[v];
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r) {
                const float xk = a0[r * MLP_N_IN + k];
#pragma unroll
                for (int v = 0; v < NV; ++v) acc[r][v] = xk * wv[v] + acc[r][v];
            }
        }
    }
#pragma unroll
    for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
        for (int v = 0; v < NV; ++v)
            AH[(lid * MLP_TROWS + r) * NV + v] = relu16(acc[r][v]);
    for (int l = 1; l < MLP_H; ++l) {
        __local const float *hin = (__local const float *)(AH + ((l - 1) * MLP_TILE + lid * MLP_TROWS) * NV);
        const __global V16 *Wl = PV + PK_WL(l) / 16;
#pragma unroll
        for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
            for (int v = 0; v < NV; ++v)
#if MLP_HAS_BIAS
                acc[r][v] = PV[PK_B(l) / 16 + v];
#else
                acc[r][v] = (V16)(0.0f);
#endif
        for (int k = 0; k < MLP_W; ++k) {
            const __global V16 *wr = Wl + k * NV;
            V16 wv[NV];
#pragma unroll
            for (int v = 0; v < NV; ++v) wv[v] = wr[v];
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r) {
                const float hk = hin[r * MLP_W + k];
#pragma unroll
                for (int v = 0; v < NV; ++v) acc[r][v] = hk * wv[v] + acc[r][v];
            }
        }
#pragma unroll
        for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
            for (int v = 0; v < NV; ++v)
                AH[(l * MLP_TILE + lid * MLP_TROWS + r) * NV + v] = relu16(acc[r][v]);
    }
    RowO z[MLP_TROWS];
    {
        __local const float *hl = (__local const float *)(AH + ((MLP_H - 1) * MLP_TILE + lid * MLP_TROWS) * NV);
        const __global V16 *Wo = PV + PK_WO / 16;
#pragma unroll
        for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
            for (int v = 0; v < NVO; ++v)
#if MLP_HAS_BIAS
                z[r].v[v] = PV[PK_BO / 16 + v];
#else
                z[r].v[v] = (V16)(0.0f);
#endif
        for (int k = 0; k < MLP_W; ++k) {
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r) {
                const float hk = hl[r * MLP_W + k];
#pragma unroll
                for (int v = 0; v < NVO; ++v) z[r].v[v] = hk * Wo[k * NVO + v] + z[r].v[v];
            }
        }
    }
    for (int r = 0; r < MLP_TROWS; ++r)
        for (int j = 0; j < N_OUT; ++j) ZT[j * MLP_TILE + lid * MLP_TROWS + r] = z[r].f[j];
}

/* Phase C of a tile: backward of the MLP_TROWS samples of work-item `lid` from the output
 * gradients in ZT: writes DZ (pre-activation gradients of the hidden layers) and, when
 * write_dx, the live rows of d_inputs. */
__attribute__((always_inline)) inline void tile_backward(
    const int lid, const int ns, const int base, const __global V16 *PV,
    __local const V16 *AH, __local V16 *DZ, __local const float *ZT,
    __global float *d_inputs, const int d_stride, const int write_dx)
{
    V16 dh[MLP_TROWS][NV];
#pragma unroll
    for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
        for (int v = 0; v < NV; ++v) dh[r][v] = (V16)(0.0f);
    {
        const __global V16 *Wos = PV + PK_WOS / 16;
        for (int j = 0; j < N_OUT; ++j) {
            V16 wv[NV];
#pragma unroll
            for (int v = 0; v < NV; ++v) wv[v] = Wos[j * NV + v];
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r) {
                const float dj = ZT[j * MLP_TILE + lid * MLP_TROWS + r];
#pragma unroll
                for (int v = 0; v < NV; ++v) dh[r][v] = dj * wv[v] + dh[r][v];
            }
        }
    }
    for (int l = MLP_H - 1; l >= 0; --l) {
        __local const V16 *hl = AH + (l * MLP_TILE + lid * MLP_TROWS) * NV;
        __local V16 *dzl = DZ + (l * MLP_TILE + lid * MLP_TROWS) * NV;
#pragma unroll
        for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
            for (int v = 0; v < NV; ++v) dzl[r * NV + v] = mask16(dh[r][v], hl[r * NV + v]);
        if (l > 0) {
            __local const float *dzf = (__local const float *)dzl;
            const __global V16 *WT = PV + PK_WLT(l) / 16;
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
                for (int v = 0; v < NV; ++v) dh[r][v] = (V16)(0.0f);
            for (int j = 0; j < MLP_W; ++j) {
                V16 wv[NV];
#pragma unroll
                for (int v = 0; v < NV; ++v) wv[v] = WT[j * NV + v];
#pragma unroll
                for (int r = 0; r < MLP_TROWS; ++r) {
                    const float dj = dzf[r * MLP_W + j];
#pragma unroll
                    for (int v = 0; v < NV; ++v) dh[r][v] = dj * wv[v] + dh[r][v];
                }
            }
        }
    }
    if (write_dx) {
        __local const float *dz0 = (__local const float *)(DZ + lid * MLP_TROWS * NV);
        const __global V16 *WT = PV + PK_W0T / 16;
        RowI dxv[MLP_TROWS];
#pragma unroll
        for (int r = 0; r < MLP_TROWS; ++r)
#pragma unroll
            for (int u = 0; u < NVI; ++u) dxv[r].v[u] = (V16)(0.0f);
        for (int j = 0; j < MLP_W; ++j) {
            V16 wv[NVI];
#pragma unroll
            for (int u = 0; u < NVI; ++u) wv[u] = WT[j * NVI + u];
#pragma unroll
            for (int r = 0; r < MLP_TROWS; ++r) {
                const float dj = dz0[r * MLP_W + j];
#pragma unroll
                for (int u = 0; u < NVI; ++u) dxv[r].v[u] = dj * wv[u] + dxv[r].v[u];
            }
        }
        for (int r = 0; r < MLP_TROWS; ++r) {
            const int sl = lid * MLP_TROWS + r;
            if (sl >= ns) continue;
            __global float *dx = d_inputs + (size_t)(base + sl) * (size_t)d_stride;
            for (int k = 0; k < MLP_N_IN; ++k) dx[k] = dxv[r].f[k];
        }
    }
}

/* Gradient rows are processed MLP_GR at a time (rows k..k+MLP_GR-1 of one matrix share
 * the stream of vectors they are multiplied with, so each vector load feeds MLP_GR FMAs):
 * per matrix, ceil(rows / MLP_GR) tasks. */
#ifndef MLP_GR
#define MLP_GR 4
#endif
#define NP0 ((MLP_N_IN + MLP_GR - 1) / MLP_GR)
#define NPL ((MLP_W + MLP_GR - 1) / MLP_GR)
#define NPO ((N_OUT + MLP_GR - 1) / MLP_GR)
#define N_TASK_W (NP0 + (MLP_H - 1) * NPL + NPO)
#if MLP_HAS_BIAS
#define N_TASKS (N_TASK_W + MLP_H + 1)
#else
#define N_TASKS N_TASK_W
#endif

/* Weight gradients of one tile: a task is MLP_GR stored rows of the gradient (of W0, a
 * W_l, or MLP_GR heads' rows of Wout) or one bias vector; `first` overwrites the group's
 * slice.  The slice G is in the stored layout; its rows of W floats start at multiples of
 * 16 floats from G, and G itself is 64-byte aligned (PARTIAL_STRIDE). */
__attribute__((always_inline)) inline void grad_tasks(const int lid, const int ns, const int first, __global float *G,
                       __local const float *A0, __local const V16 *AH,
                       __local const V16 *DZ, __local const float *ZT)
{
    for (int t = lid; t < N_TASKS; t += MLP_WG) {
        if (t < N_TASK_W) {
            __local const float *ap;
            __local const V16 *vp;
            int astr, rstr, goff, nrow;
            if (t < NP0) {
                const int k = MLP_GR * t;
                ap = A0 + k;
                astr = MLP_N_IN;
                rstr = 1;
                vp = DZ;
                goff = k * MLP_W;
                nrow = MLP_N_IN - k;
            } else if (t < NP0 + (MLP_H - 1) * NPL) {
                const int u = t - NP0;
                const int l = 1 + u / NPL, k = MLP_GR * (u - (l - 1) * NPL);
                ap = (__local const float *)(AH + (l - 1) * MLP_TILE * NV) + k;
                astr = MLP_W;
                rstr = 1;
                vp = DZ + l * MLP_TILE * NV;
                goff = OFF_WL(l) + k * MLP_W;
                nrow = MLP_W - k;
            } else {
                const int j = MLP_GR * (t - NP0 - (MLP_H - 1) * NPL);
                ap = ZT + j * MLP_TILE;
                astr = 1;
                rstr = MLP_TILE;
                vp = AH + (MLP_H - 1) * MLP_TILE * NV;
                goff = OFF_WOUT + j * MLP_W;
                nrow = N_OUT - j;
            }
            /* rows past the matrix end (nrow < MLP_GR) re-read row 0, and are discarded */
            int ro[MLP_GR];
#pragma unroll
            for (int i = 0; i < MLP_GR; ++i) ro[i] = (i < nrow ? i : 0) * rstr;
            V16 acc[MLP_GR][NV];
#pragma unroll
            for (int i = 0; i < MLP_GR; ++i)
#pragma unroll
                for (int v = 0; v < NV; ++v) acc[i][v] = (V16)(0.0f);
            for (int s = 0; s < ns; ++s) {
                __local const float *as = ap + s * astr;
                __local const V16 *row = vp + s * NV;
                float a[MLP_GR];
#pragma unroll
                for (int i = 0; i < MLP_GR; ++i) a[i] = as[ro[i]];
#pragma unroll
                for (int v = 0; v < NV; ++v) {
                    const V16 x = row[v];
#pragma unroll
                    for (int i = 0; i < MLP_GR; ++i) acc[i][v] = a[i] * x + acc[i][v];
                }
            }
#pragma unroll
            for (int i = 0; i < MLP_GR; ++i) {
                if (i < nrow) {
                    __global V16 *g = (__global V16 *)(G + goff + i * MLP_W);
#pragma unroll
                    for (int v = 0; v < NV; ++v) g[v] = first ? acc[i][v] : g[v] + acc[i][v];
                }
            }
        }
#if MLP_HAS_BIAS
        else {
            const int l = t - N_TASK_W;
            if (l < MLP_H) {
                V16 acc[NV];
#pragma unroll
                for (int v = 0; v < NV; ++v) acc[v] = (V16)(0.0f);
                for (int s = 0; s < ns; ++s) {
                    __local const V16 *row = DZ + (l * MLP_TILE + s) * NV;
#pragma unroll
                    for (int v = 0; v < NV; ++v) acc[v] += row[v];
                }
                __global V16 *g = (__global V16 *)(G + OFF_B(l));
#pragma unroll
                for (int v = 0; v < NV; ++v) g[v] = first ? acc[v] : g[v] + acc[v];
            } else {
                for (int j = 0; j < N_OUT; ++j) {
                    float a = 0.0f;
                    for (int s = 0; s < ns; ++s) a += ZT[j * MLP_TILE + s];
                    G[OFF_BOUT + j] = first ? a : G[OFF_BOUT + j] + a;
                }
            }
        }
#endif
    }
}

/* Row stride (floats) of the per-group partial gradient slices: N_PARAMS rounded up to 16
 * so that every slice (and every gradient row in it) is 64-byte aligned. */
#define PARTIAL_STRIDE (((N_PARAMS + 15) / 16) * 16)

/* The fused training kernel: launch G work-groups of MLP_WG work-items (G <= n_tiles), a
 * tile of MLP_TILE = MLP_WG * MLP_TROWS samples each (a multiple of 16); group g processes
 * tiles g, g+G, ... and accumulates its gradient in partial[g*PARTIAL_STRIDE ..] and its
 * loss sums in partial_loss[g*LS_N ..].  Per tile: A forward (per work-item), B loss (16
 * samples at a time), C backward (per work-item), D weight gradients (rows per
 * work-item) and the loss sums.  `packed` from mlp_pack (PK_TRAIN floats). */
#if (MLP_TILE % 16) != 0
#error "MLP_TILE (MLP_WG * MLP_TROWS) must be a multiple of 16"
#endif
__kernel __attribute__((reqd_work_group_size(MLP_WG, 1, 1)))
void mlp_train(__global const float *packed,
               __global const float *inputs, const int stride,
               __global const float *targets, __global const int *labels,
               __global const float *weights, const int has_weights,
               const int n, const int n_tiles, __global const float *coef,
               __global float *partial, __global float *partial_loss,
               __global float *d_inputs, const int d_stride, const int write_dx)
{
    __local float A0[MLP_TILE * MLP_N_IN];
    __local V16 AH[MLP_H * MLP_TILE * NV];
    __local V16 DZ[MLP_H * MLP_TILE * NV];
    __local V16 ZT[N_OUT * MLP_TILE / 16];
    __local V16 TT[8 * MLP_TILE / 16];
    __local V16 WL[MLP_TILE / 16];
    __local V16 HM[MLP_TILE / 16];
    __local int16 LB[MLP_TILE / 16];
    __local V16 LS[LS_N * MLP_TILE / 16];
    const int lid = get_local_id(0);
    const int grp = get_group_id(0);
    const int ngrp = get_num_groups(0);
    const __global V16 *PV = (const __global V16 *)packed;
    __global float *G = partial + (size_t)grp * PARTIAL_STRIDE;
    __global float *GL = partial_loss + grp * LS_N;
    __local float *ZTf = (__local float *)ZT;
    __local float *LSf = (__local float *)LS;
    int first = 1;
    for (int tile = grp; tile < n_tiles; tile += ngrp) {
        const int base = tile * MLP_TILE;
        const int ns = n - base < MLP_TILE ? n - base : MLP_TILE;
        tile_forward(lid, ns, base, PV, inputs, stride, targets, labels, weights, has_weights,
                     A0, AH, ZTf, (__local float *)TT, (__local float *)WL,
                     (__local float *)HM, (__local int *)LB, LSf);
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int c = lid; c < MLP_TILE / 16; c += MLP_WG)
            loss16(c, coef, ZT, TT, WL, HM, LB, LS);
        barrier(CLK_LOCAL_MEM_FENCE);
        tile_backward(lid, ns, base, PV, AH, DZ, ZTf, d_inputs, d_stride, write_dx);
        barrier(CLK_LOCAL_MEM_FENCE);
        grad_tasks(lid, ns, first, G, A0, AH, DZ, ZTf);
        for (int c = lid; c < LS_N; c += MLP_WG) {
            float a = 0.0f;
            if (c < 6)
                for (int s = 0; s < ns; ++s) a += LSf[c * MLP_TILE + s];
            GL[c] = first ? a : GL[c] + a;
        }
        first = 0;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

/* grads[off + i] (+)= sum over groups of partial[g][i], in group order; counts non-finite
 * sums in flags[0]. */
__kernel void mlp_reduce(__global const float *partial, const int n_groups,
                         __global float *grads, const int off, const int accumulate,
                         volatile __global int *flags)
{
    const int i = get_global_id(0);
    if (i >= N_PARAMS) return;
    float a = 0.0f;
    for (int g = 0; g < n_groups; ++g) a += partial[(size_t)g * PARTIAL_STRIDE + i];
    if (!fin(a)) atomic_inc(flags);
    grads[off + i] = accumulate ? grads[off + i] + a : a;
}

/* One work-item: task means, terms, total, s_i gradients (into grads at off_loss) and the
 * flags -> loss_out (layout: nif_cl.loss.LOSS_OUT). */
__kernel void mlp_finalize(__global const float *params, const int off_loss,
                           __global const float *partial_loss, const int n_groups,
                           __global const float *coef, __global const int *flags,
                           __global float *grads, const int accumulate,
                           __global float *loss_out)
{
    if (get_global_id(0) != 0) return;
    float S[LS_N];
    for (int c = 0; c < LS_N; ++c) S[c] = 0.0f;
    for (int g = 0; g < n_groups; ++g)
        for (int c = 0; c < LS_N; ++c) S[c] += partial_loss[g * LS_N + c];
    const float sw = coef[5], swh = coef[6];
    int nonf = flags[0];
    float total = 0.0f;
    for (int i = 0; i < 5; ++i) {
        const float cnt = i == 0 ? sw : swh;
        const float L = cnt > 0.0f ? S[i] / cnt : 0.0f;
#if LOSS_WEIGHTING == 0 && !LOSS_EXTRAS
        /* the paper's loss, written as before priorities and floors (loss.h: LOSS_EXTRAS) */
        const float s = params[off_loss + i];
        const float lam = task_kind(i) * exp(-s);
        const float term = cnt > 0.0f ? lam * L + 0.5f * s : 0.0f;
        const float gs = cnt > 0.0f ? 0.5f - lam * L : 0.0f;
#elif LOSS_WEIGHTING == 0
        const float s = params[off_loss + i];
        const float p = task_prio(i);
        /* s enters as max(s, floor): below the floor the term is constant and s stays */
        const float se = fmax(s, task_smin(i));
        const float lam = p * (task_kind(i) * exp(-se));
        const float term = cnt > 0.0f ? lam * L + (0.5f * p) * se : 0.0f;
        const float gs = cnt > 0.0f && s > task_smin(i) ? 0.5f * p - lam * L : 0.0f;
#else
        const float term = cnt > 0.0f ? fixed_w(i) * L : 0.0f;
        const float gs = 0.0f;
#endif
        if (!fin(gs)) ++nonf;
        grads[off_loss + i] = accumulate ? grads[off_loss + i] + gs : gs;
        loss_out[1 + i] = L;
        loss_out[6 + i] = term;
        total += term;
    }
    const int flag = S[5] > 0.0f || nonf > 0 || !fin(total);
    loss_out[0] = flag ? NAN : total;
    loss_out[11] = sw;
    loss_out[12] = swh;
    loss_out[13] = S[5];
    loss_out[14] = (float)nonf;
    loss_out[15] = flag ? 1.0f : 0.0f;
}
