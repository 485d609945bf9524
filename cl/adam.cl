/* Adam over the whole flat parameter buffer, with a non-finite guard and decoupled weight decay.
 *
 * Host side: nif_cl/optim.py; float64 twin: nif_cl/reference/adam.py.
 *
 * Per step the host enqueues adam_check then adam_update with the same `attempt` number (the
 * 0-based count of step() calls), without waiting.  `state` (int32[2]) lives on the device:
 *   state[0]  attempt number of the latest step whose gradients (or loss) were non-finite
 *             (-1 before any);
 *   state[1]  number of skipped steps so far.
 * adam_check sets state[0] = attempt (and counts the skip once) when it finds a NaN or Inf;
 * adam_update then does nothing for that attempt.  The bias correction uses
 * t = attempt + 1 - state[1], the number of steps actually applied including this one, so a
 * skipped step leaves no trace in the moments, the parameters or t.
 *
 * Work split: each work-item owns the contiguous range [w*chunk, (w+1)*chunk) (the host picks
 * chunk: large on CPUs, 1 on GPUs so neighbouring work-items touch neighbouring floats).
 */
#include "common.h"   /* NIF_NONFINITE_BITS: Inf or NaN, a bit test (fast-math safe) */

__kernel void adam_check(const __global float *grads, const int n,
                         const __global float *loss, const int has_loss,
                         __global int *state, const int attempt, const int chunk)
{
    const int w = (int)get_global_id(0);
    const int start = w * chunk;
    const int end = start + chunk < n ? start + chunk : n;
    uint bad = 0u;
    for (int i = start; i < end; ++i) {
        uint u = as_uint(grads[i]);
        bad |= NIF_NONFINITE_BITS(u) ? 1u : 0u;
    }
    if (w == 0 && has_loss) {
        uint u = as_uint(loss[0]);
        bad |= NIF_NONFINITE_BITS(u) ? 1u : 0u;
    }
    if (bad) {
        /* only the first work-item to mark this attempt counts the skip */
        int old = atomic_xchg(&state[0], attempt);
        if (old != attempt) atomic_inc(&state[1]);
    }
}

/* seg_end[s]: end (exclusive) of segment s; segments tile [0, n) in order; seg_wd[s] is the
 * decoupled weight-decay coefficient of segment s (0 for groups without decay). */
__kernel void adam_update(__global float *params, const __global float *grads,
                          __global float *m, __global float *v, const int n,
                          const __global int *state, const int attempt,
                          const float lr, const float beta1, const float beta2,
                          const float one_minus_beta1, const float one_minus_beta2,
                          const float log_beta1, const float log_beta2, const float eps,
                          const __global int *seg_end, const __global float *seg_wd,
                          const int n_seg, const int chunk)
{
    if (state[0] == attempt) return;            /* this step was found non-finite */
    const int w = (int)get_global_id(0);
    const int start = w * chunk;
    const int end = start + chunk < n ? start + chunk : n;
    if (start >= end) return;
    const float t = (float)(attempt + 1 - state[1]);
    /* 1 - beta^t = -expm1(t*log(beta)): accurate even when beta^t is close to 1 */
    const float bc1 = -expm1(t * log_beta1);
    const float bc2 = -expm1(t * log_beta2);
    const float step_size = lr / bc1;
    const float inv_sqrt_bc2 = 1.0f / sqrt(bc2);
    int lo = 0;
    for (int s = 0; s < n_seg; ++s) {
        const int hi = seg_end[s];
        const int a = start > lo ? start : lo;
        const int b = end < hi ? end : hi;
        if (a < b) {
            const float decay = lr * seg_wd[s];
            for (int i = a; i < b; ++i) {
                const float g = grads[i];
                const float mi = beta1 * m[i] + one_minus_beta1 * g;
                const float vi = beta2 * v[i] + one_minus_beta2 * (g * g);
                const float p = params[i];
                const float denom = sqrt(vi) * inv_sqrt_bc2 + eps;
                params[i] = p - decay * p - step_size * mi / denom;
                m[i] = mi;
                v[i] = vi;
            }
        }
        lo = hi;
        if (lo >= end) break;
    }
}
