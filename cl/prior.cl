/* Distance prior (FieldConfig.prior_resolution; docs/design.md §10): a dense scalar grid over
 * the rest cube, sampled trilinearly at each encoded point, written as extra input columns.
 *
 * Host side: nif_cl/nn/prior.py; float64 twin: nif_cl/reference/encoding.py
 * (prior_sample).  The grid has (RES+1)^3 vertices at i/RES, stored in the model's flat
 * parameter buffer at params[offset + ix + (RES+1)*(iy + (RES+1)*iz)] (the hash grid's dense
 * indexing); it is data, never trained.  Cell choice as in the hash grid: x clamped to [0,1]
 * (NaN -> 0), pos = x*RES, i0 = min(floor(pos), RES-1), u = pos - i0; corner weights
 * (1-u) or u per axis.  An invalid point (valid[n*P + p] == 0) gets 0.
 *   output: inputs[n*stride + col + p].
 * One work-item per point; plain scalar code (the columns are few: P per sample). */
#include "common.h"

static inline float prior_clamp01(float x)
{
    /* NaN fails both comparisons and becomes 0, as in the encoding */
    return (x >= 0.0f) ? ((x <= 1.0f) ? x : 1.0f) : 0.0f;
}

__kernel void prior_sample(const __global float *params, const int offset, const int res,
                           const __global float *points, const __global uchar *valid,
                           const int has_valid, __global float *inputs, const int stride,
                           const int col, const int n_samples, const int n_points)
{
    const int gid = (int)get_global_id(0);
    if (gid >= n_samples * n_points) return;
    const int n = gid / n_points;
    const int p = gid - n * n_points;
    __global float *out = inputs + (size_t)n * (size_t)stride + (size_t)col + p;
    if (has_valid && !valid[gid]) {
        *out = 0.0f;
        return;
    }
    const __global float *x = points + 3 * (size_t)gid;
    int i0[3];
    float u[3];
    for (int a = 0; a < 3; ++a) {
        const float pos = prior_clamp01(x[a]) * (float)res;
        int i = (int)pos;                 /* pos >= 0: truncation is floor */
        if (i > res - 1) i = res - 1;
        i0[a] = i;
        u[a] = pos - (float)i;
    }
    const int s1 = res + 1;
    const __global float *g = params + offset;
    float acc = 0.0f;
    for (int c = 0; c < 8; ++c) {
        const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
        const float w = (dx ? u[0] : 1.0f - u[0]) * (dy ? u[1] : 1.0f - u[1]) *
                        (dz ? u[2] : 1.0f - u[2]);
        const size_t idx = (size_t)(i0[0] + dx) +
                           (size_t)s1 * ((size_t)(i0[1] + dy) + (size_t)s1 * (size_t)(i0[2] + dz));
        acc += w * g[idx];
    }
    *out = acc;
}
