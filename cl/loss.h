/* The multi-task loss of nif_cl's fused training step (cl/mlp.cl): its -D knobs, the
 * "good sample" test and the per-task weights of mlp_prepare / mlp_finalize, and loss16,
 * the loss and its gradient for 16 samples at a time on float16 lanes (phase B of mlp_train).
 * OpenCL C 1.2.  Float64 twin: nif_cl/reference/loss.py; host glue: nif_cl/nn/loss.py
 * (LossConfig.defines gives the LOSS_* defines).
 *
 * Not a stand-alone header: cl/mlp.cl includes it after its own network defines (MLP_N_IN,
 * MLP_M, MLP_DIST_ACT, MLP_MAX_DIST, MLP_TILE), the V16 type and its fin / relu16 helpers,
 * which the code below uses.
 */
#ifndef NIF_CL_LOSS_H
#define NIF_CL_LOSS_H

#if !defined(MLP_N_IN) || !defined(MLP_M) || !defined(MLP_DIST_ACT) || !defined(MLP_MAX_DIST) || !defined(MLP_TILE)
#error "cl/loss.h is included by cl/mlp.cl, after the network defines, V16, fin and relu16"
#endif

/* loss: weighting 0 uncertainty, 1 fixed; distance loss 0 log-MSE, 1 normalized MSE */
#ifndef LOSS_WEIGHTING
#define LOSS_WEIGHTING 0
#endif
#ifndef LOSS_DIST
#define LOSS_DIST 0
#endif
#ifndef LOSS_DIST_EPS
#define LOSS_DIST_EPS 1e-3f
#endif
#ifndef LOSS_NORMAL_EPS
#define LOSS_NORMAL_EPS 1e-6f
#endif
#ifndef LOSS_FIXED_W0
#define LOSS_FIXED_W0 1.0f
#endif
#ifndef LOSS_FIXED_W1
#define LOSS_FIXED_W1 1.0f
#endif
#ifndef LOSS_FIXED_W2
#define LOSS_FIXED_W2 1.0f
#endif
#ifndef LOSS_FIXED_W3
#define LOSS_FIXED_W3 1.0f
#endif
#ifndef LOSS_FIXED_W4
#define LOSS_FIXED_W4 1.0f
#endif

/* LOSS_EXTRAS: 1 when some task priority is not 1 or some loss floor is set
 * (nif_cl.nn.loss.Loss.defines); 0 (default) compiles the uncertainty weighting exactly as
 * it was before priorities and floors existed, because the same value written with them
 * (p * (k exp(-s)) L + (0.5 p) s with p = 1) lets the compiler contract the products into
 * FMAs differently: training drifted by float rounding (measured: parameters up to 4.5e-4
 * apart after 40 steps), and old tables no longer regenerated bit for bit. */
#ifndef LOSS_EXTRAS
#define LOSS_EXTRAS 0
#endif

/* task priorities p_i of the uncertainty weighting (LossConfig.task_priorities): the whole
 * task term p_i (k_i exp(-s_i) L_i + s_i / 2) is scaled, so at the s_i optimum the task's
 * effective weight is p_i / (2 L_i); 1 = the paper's loss */
#ifndef LOSS_PRIO0
#define LOSS_PRIO0 1.0f
#endif
#ifndef LOSS_PRIO1
#define LOSS_PRIO1 1.0f
#endif
#ifndef LOSS_PRIO2
#define LOSS_PRIO2 1.0f
#endif
#ifndef LOSS_PRIO3
#define LOSS_PRIO3 1.0f
#endif
#ifndef LOSS_PRIO4
#define LOSS_PRIO4 1.0f
#endif

/* the lowest s_i the uncertainty weighting uses (LossConfig.loss_floors): s_i enters the
 * weight as max(s_i, LOSS_SMIN_i) = max(s_i, log(2 k_i L_floor)), so a task whose loss goes
 * to 0 (a constant albedo) cannot take an unbounded weight; -FLT_MAX = no floor (paper) */
#ifndef LOSS_SMIN0
#define LOSS_SMIN0 (-FLT_MAX)
#endif
#ifndef LOSS_SMIN1
#define LOSS_SMIN1 (-FLT_MAX)
#endif
#ifndef LOSS_SMIN2
#define LOSS_SMIN2 (-FLT_MAX)
#endif
#ifndef LOSS_SMIN3
#define LOSS_SMIN3 (-FLT_MAX)
#endif
#ifndef LOSS_SMIN4
#define LOSS_SMIN4 (-FLT_MAX)
#endif

inline float task_smin(const int i)
{
    return i == 0 ? LOSS_SMIN0 : i == 1 ? LOSS_SMIN1 : i == 2 ? LOSS_SMIN2
         : i == 3 ? LOSS_SMIN3 : LOSS_SMIN4;
}

inline float task_prio(const int i)
{
    return i == 0 ? LOSS_PRIO0 : i == 1 ? LOSS_PRIO1 : i == 2 ? LOSS_PRIO2
         : i == 3 ? LOSS_PRIO3 : LOSS_PRIO4;
}

inline float fixed_w(const int i)
{
    return i == 0 ? LOSS_FIXED_W0 : i == 1 ? LOSS_FIXED_W1 : i == 2 ? LOSS_FIXED_W2
         : i == 3 ? LOSS_FIXED_W3 : LOSS_FIXED_W4;
}

/* k_i: 1 for classification (occlusion, material), 0.5 for regression */
inline float task_kind(const int i) { return (i == 0 || i == 4) ? 1.0f : 0.5f; }

/* The "good sample" test shared by mlp_prepare and mlp_train (see nif_cl/loss.py). */
inline int sample_ok(const __global float *x, const __global float *tg, const int lab,
                     const float w, int *hit)
{
    int ok = fin(w) && w >= 0.0f;
    for (int k = 0; k < MLP_N_IN; ++k) ok &= fin(x[k]);
    const float y = tg[0];
    ok &= fin(y);
    const int ht = y > 0.5f;
    if (ht) {
        for (int c = 1; c < 8; ++c) ok &= fin(tg[c]);
        ok &= tg[1] >= 0.0f;
        ok &= (lab >= 0) && (lab < MLP_M);
    }
    *hit = ht;
    return ok;
}

/* Mask helpers on float16 (no builtin calls): m is an int16 from a comparison (-1 true). */
inline V16 vsel(const V16 f, const V16 t, const int16 m)
{
    return as_float16((as_int16(t) & m) | (as_int16(f) & ~m));
}
inline V16 vone(const int16 m) { return as_float16(as_int16((V16)(1.0f)) & m); }
inline V16 vabs(const V16 v) { return as_float16(as_int16(v) & (int16)(0x7fffffff)); }
inline V16 vsigm(const V16 z) { return (V16)(1.0f) / ((V16)(1.0f) + exp(-z)); }

/* The loss of 16 samples at once (tile rows 16c .. 16c+15), on the transposed tile arrays:
 * ZT[j*TILE + sl] holds z_out on entry and dTotal/dz_out on exit (with the batch
 * coefficients coef[i] = lambda_i / count_i folded in); TT[c*TILE + sl] the targets
 * (zeroed where unused), WL the weights (0 for bad or absent rows), HM 1 on good hits,
 * LB the labels (0 where unused); LS[i*TILE + sl] gets the weighted loss terms.  Every
 * lane is computed on finite values and masked by its weight and hit flag. */
__attribute__((always_inline)) inline void loss16(const int c, __global const float *coef,
                                                  __local V16 *ZT, __local const V16 *TT,
                                                  __local const V16 *WL, __local const V16 *HM,
                                                  __local const int16 *LB, __local V16 *LS)
{
#define TV (MLP_TILE / 16)
    const V16 w = WL[c];
    const V16 hw = w * HM[c];  /* weight of the hit-only tasks */
    const V16 y = TT[0 * TV + c];

    /* occlusion: stable BCE; one exp(-|z|) for the loss and the sigmoid */
    const V16 zo = ZT[0 * TV + c];
    const V16 e0 = exp(-vabs(zo));
    const V16 i0 = (V16)(1.0f) / ((V16)(1.0f) + e0);
    const V16 p0 = vsel(e0 * i0, i0, zo >= (V16)(0.0f));
    LS[0 * TV + c] = w * (relu16(zo) - zo * y + log1p(e0));
    ZT[0 * TV + c] = (coef[0] * w) * (p0 - y);

    /* distance */
    const V16 zd = ZT[1 * TV + c];
    V16 D = TT[1 * TV + c];
#if MLP_DIST_ACT == 0
    const V16 d = relu16(zd);
    const V16 dd = vone(zd > (V16)(0.0f));
#else
    const V16 sg = vsigm(zd);
    const V16 d = MLP_MAX_DIST * sg;
    const V16 dd = MLP_MAX_DIST * sg * ((V16)(1.0f) - sg);
    D = relu16(D);
    D = vsel(D, (V16)(MLP_MAX_DIST), D > (V16)(MLP_MAX_DIST));
#endif
#if LOSS_DIST == 0
    const V16 rr = log((d + LOSS_DIST_EPS) / (D + LOSS_DIST_EPS));
    LS[1 * TV + c] = hw * rr * rr;
    ZT[1 * TV + c] = (coef[1] * hw) * ((2.0f * rr) / (d + LOSS_DIST_EPS)) * dd;
#else
    const V16 rr = (d - D) * (1.0f / MLP_MAX_DIST);
    LS[1 * TV + c] = hw * rr * rr;
    ZT[1 * TV + c] = (coef[1] * hw) * (rr * (2.0f / MLP_MAX_DIST)) * dd;
#endif

    /* normal: 1 - cos, both normalized with a safe epsilon */
    {
        const float e2 = LOSS_NORMAL_EPS * LOSS_NORMAL_EPS;
        const V16 nx = ZT[2 * TV + c], ny = ZT[3 * TV + c], nz = ZT[4 * TV + c];
        const V16 inv_n = (V16)(1.0f) / sqrt(nx * nx + ny * ny + nz * nz + e2);
        const V16 ux = nx * inv_n, uy = ny * inv_n, uz = nz * inv_n;
        const V16 tx0 = TT[2 * TV + c], ty0 = TT[3 * TV + c], tz0 = TT[4 * TV + c];
        const V16 inv_t = (V16)(1.0f) / sqrt(tx0 * tx0 + ty0 * ty0 + tz0 * tz0 + e2);
        const V16 tx = tx0 * inv_t, ty = ty0 * inv_t, tz = tz0 * inv_t;
        const V16 cs = ux * tx + uy * ty + uz * tz;
        LS[2 * TV + c] = hw * ((V16)(1.0f) - cs);
        const V16 kn = -(coef[2] * hw) * inv_n;
        ZT[2 * TV + c] = kn * (tx - cs * ux);
        ZT[3 * TV + c] = kn * (ty - cs * uy);
        ZT[4 * TV + c] = kn * (tz - cs * uz);
    }

    /* albedo: sigmoid, L1 averaged over RGB (sign(0) = 0) */
    {
        V16 l1 = (V16)(0.0f);
        const V16 ka = (coef[3] * (1.0f / 3.0f)) * hw;
        for (int ch = 0; ch < 3; ++ch) {
            const V16 a = vsigm(ZT[(5 + ch) * TV + c]);
            const V16 df = a - TT[(5 + ch) * TV + c];
            l1 += vabs(df);
            const V16 sg_df = vone(df > (V16)(0.0f)) - vone(df < (V16)(0.0f));
            ZT[(5 + ch) * TV + c] = ka * sg_df * a * ((V16)(1.0f) - a);
        }
        LS[3 * TV + c] = hw * l1 * (1.0f / 3.0f);
    }

    /* material: softmax cross-entropy */
    {
        const int16 lab = LB[c];
        V16 zm = ZT[8 * TV + c];
        for (int j = 1; j < MLP_M; ++j) {
            const V16 zj = ZT[(8 + j) * TV + c];
            zm = vsel(zm, zj, zj > zm);
        }
        V16 se = (V16)(0.0f), zl = (V16)(0.0f);
        for (int j = 0; j < MLP_M; ++j) {
            const V16 zj = ZT[(8 + j) * TV + c];
            const V16 ex = exp(zj - zm);
            se += ex;
            zl = vsel(zl, zj, lab == (int16)(j));
            ZT[(8 + j) * TV + c] = ex;  /* kept for the gradient below */
        }
        LS[4 * TV + c] = hw * (zm + log(se) - zl);
        const V16 km = coef[4] * hw;
        const V16 inv_se = (V16)(1.0f) / se;
        for (int j = 0; j < MLP_M; ++j)
            ZT[(8 + j) * TV + c] = km * (ZT[(8 + j) * TV + c] * inv_se - vone(lab == (int16)(j)));
    }
#undef TV
}

#endif /* NIF_CL_LOSS_H */
