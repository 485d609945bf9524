"""Query windows: traversal segments → network inputs, and predicted distances → hits
(docs/design.md §9).  Shared by training (:mod:`nif_cl.training.dataset`) and inference
(:mod:`nif_cl.model.model`), so both see exactly the same windows.

A ray's segments ``0, 1, 2, …`` (from :meth:`nif_cl.rt.traverse.Traverser.traverse`, in ray
order) are grouped into windows of ``K`` consecutive segments (``segments_per_query``):
window ``w`` covers segments ``[wK, wK + K)``.  Its network inputs are the ``2K`` rest points
``r0_0, r1_0, r0_1, r1_1, …`` (:func:`nif_cl.nn.encoding.assemble_window`), a slot past the
ray's last segment is zero with its segment flag 0 (``n_flags = K``).

Reconstruction of the user's hit from a predicted distance ``D`` (:meth:`Windows.reconstruct`):

* ``distance_space="rest"``: ``D`` is ``D_rest``, the length along the window's rest chords
  (docs/design.md §8).  With chord lengths ``L_j = |r1_j - r0_j|`` and ``C_j = Σ_{i<j} L_i``, the hit
  is on the first segment ``k`` with ``L_k > 0`` and ``D <= C_k + L_k``, at
  ``s = (D - C_k) / L_k``; ``t = t0_k + s (t1_k - t0_k)``, rest point
  ``r0_k + s (r1_k - r0_k)``.  This inverts the ground truth's ``D_rest`` exactly (up to
  rounding).  Zero-length chords are skipped (the ground truth cannot hit them either); a
  boundary value ``D = C_k + L_k`` goes to the earlier segment (``s = 1``).
* ``distance_space="deformed"``: ``D`` is the paper's ``D``, measured from the window's
  first entry: ``t = t0_first + D``.  The segment ``k`` is the one whose ``[t0_k, t1_k]``
  contains ``t``; a ``t`` that falls in a gap between two segments (empty voxels crossed
  between them) is snapped to the nearer segment end (ties: the earlier one), because a
  hit can only lie in an occupied voxel.

**Clamping** (a choice; docs/design.md only says "reconstruct"): the predicted distance is clamped
to the window's extent — ``[0, Σ L_j]`` in rest space, ``[t0_first, t1_last]`` in deformed
space — so a network that overshoots puts the hit at the window's last exit, never past
it (the next window is the next query's business).  A non-finite predicted distance is
treated as 0 (the window's entry), and counted in ``Reconstruction.n_nonfinite``.

Normals (:func:`deformed_normals`): ``normal_space="rest"`` → ``J^{-T} n_rest`` with ``J``
the trilinear Jacobian of voxel ``k`` in the ray's pose at the rest hit point, by exactly
the ground truth's formula (:mod:`nif_cl.reference.ground_truth`: local ``uvw = R r - ijk``
clamped to ``[0,1]^3``, ``J^{-T} n`` via the cofactor columns times ``sign det J``), then
normalized; ``"deformed"`` → the prediction, normalized.  A zero vector stays zero.

Everything here is vectorized float64 NumPy over the windows (a window's ``K`` is small and
the work is a few dozen flops a window, far below the traversal's and the network's).

The query engine (:mod:`nif_cl.model.query`, ``cl/query.cl``) builds the same windows on the device
straight from the traversal and repeats :meth:`Windows.reconstruct` and
:func:`rest_to_deformed_normal` there; this module's float64 code is its reference.

:func:`rest_to_deformed_normal` evaluates the trilinear Jacobian as 3×3 component arrays
(the same products summed in the same order as the plain ``einsum`` formula kept in
:mod:`nif_cl.reference.windows`, equal bit for bit, and faster).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..nn.encoding import assemble_window

__all__ = ["Windows", "Reconstruction", "DISTANCE_SPACES", "NORMAL_SPACES",
           "window_counts", "enumerate_windows", "rest_to_deformed_normal", "deformed_normals"]

DISTANCE_SPACES = ("rest", "deformed")
NORMAL_SPACES = ("rest", "deformed")


def _check_K(K) -> int:
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or int(K) < 1:
        raise ValueError(f"segments per window K must be an integer >= 1, got {K!r}")
    return int(K)


def window_counts(count, K) -> np.ndarray:
    """Number of windows of ``K`` segments of each ray with ``count (n,)`` segments:
    ``ceil(count / K)``."""
    K = _check_K(K)
    c = np.asarray(count, dtype=np.int64)
    if (c < 0).any():
        raise ValueError("segment counts must be >= 0")
    return (c + K - 1) // K


def enumerate_windows(count, K, last=None):
    """All ``(ray, window)`` pairs of rays with ``count (n,)`` segments, ray-major, windows
    in order: returns ``rays (m,) int64`` and ``window (m,) int64`` (the window index; its
    first slot is ``window * K``).  ``last (n,)``: the last window to include per ray
    (inclusive; ``-1`` or anything past the ray's windows means all of them)."""
    nw = window_counts(count, K)
    if last is not None:
        la = np.broadcast_to(np.asarray(last, dtype=np.int64), nw.shape)
        nw = np.where((la >= 0) & (la < nw), la + 1, nw)
    rays = np.repeat(np.arange(nw.size, dtype=np.int64), nw)
    first = np.cumsum(nw) - nw
    win = np.arange(rays.size, dtype=np.int64) - np.repeat(first, nw)
    return rays, win


@dataclass
class Reconstruction:
    """The hit a window's predicted distance stands for: ``t (m,)`` absolute deformed ray
    parameter, ``k (m,)`` segment in the window, ``s (m,)`` chord parameter in it,
    ``rest_point (m,3)``, ``voxel (m,)`` (occupied index), ``n_nonfinite`` predictions that
    were not finite (treated as 0)."""

    t: np.ndarray
    k: np.ndarray
    s: np.ndarray
    rest_point: np.ndarray
    voxel: np.ndarray
    n_nonfinite: int = 0


class Windows:
    """A batch of ``m`` windows of ``K`` segments (float64 host arrays).

    ``rays (m,)`` (ray index of each window in its source), ``start (m,)`` (the window's
    first segment slot), ``voxel (m,K)`` (−1 on an empty slot), ``t0, t1 (m,K)``,
    ``r0, r1 (m,K,3)`` (zero on an empty slot), ``valid (m,K) bool``.  Slot 0 of every
    window must be valid (a window starts at a segment)."""

    def __init__(self, K, voxel, t0, t1, r0, r1, valid, rays=None, start=None):
        self.K = _check_K(K)
        self.valid = np.asarray(valid, dtype=bool)
        m = self.valid.shape[0]
        if self.valid.shape != (m, self.K):
            raise ValueError(f"valid must be (m, K={self.K}), got {self.valid.shape}")
        v = self.valid
        self.voxel = np.where(v, np.asarray(voxel, dtype=np.int64), -1)
        self.t0 = np.where(v, np.asarray(t0, dtype=np.float64), 0.0)
        self.t1 = np.where(v, np.asarray(t1, dtype=np.float64), 0.0)
        self.r0 = np.where(v[..., None], np.asarray(r0, dtype=np.float64), 0.0)
        self.r1 = np.where(v[..., None], np.asarray(r1, dtype=np.float64), 0.0)
        for name in ("voxel", "t0", "t1"):
            if getattr(self, name).shape != (m, self.K):
                raise ValueError(f"{name} must be (m, K) = {(m, self.K)}")
        for name in ("r0", "r1"):
            if getattr(self, name).shape != (m, self.K, 3):
                raise ValueError(f"{name} must be (m, K, 3) = {(m, self.K, 3)}")
        if m and not v[:, 0].all():
            i = int(np.flatnonzero(~v[:, 0])[0])
            raise ValueError(f"window {i} has no segment in its first slot")
        for name in ("t0", "t1", "r0", "r1"):
            a = getattr(self, name)
            if not np.isfinite(a).all():
                raise ValueError(f"non-finite {name} in a valid window slot")
        self.rays = (np.arange(m, dtype=np.int64) if rays is None
                     else np.asarray(rays, dtype=np.int64).reshape(m))
        self.start = (np.zeros(m, dtype=np.int64) if start is None
                      else np.asarray(start, dtype=np.int64).reshape(m))

    def __len__(self):
        return int(self.valid.shape[0])

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_segments(cls, segments, rays, start, K) -> "Windows":
        """Windows of ``segments`` (a :class:`nif_cl.rt.traverse.Segments`, or anything with
        host arrays ``count (n,)``, ``voxel, t0, t1 (n,S)``, ``r0, r1 (n,S,3)``): window ``i``
        is ray ``rays[i]``'s slots ``start[i] .. start[i]+K-1``; slots at or past the ray's
        ``count`` (or the capacity ``S``) are empty."""
        K = _check_K(K)
        rays = np.asarray(rays, dtype=np.int64).reshape(-1)
        start = np.broadcast_to(np.asarray(start, dtype=np.int64), rays.shape)
        count = np.asarray(segments.count, dtype=np.int64)
        vox = np.asarray(segments.voxel)
        S = vox.shape[1]
        if rays.size and (rays.min() < 0 or rays.max() >= count.shape[0]):
            raise ValueError(f"ray indices outside [0, {count.shape[0]})")
        if (start < 0).any():
            raise ValueError("window starts must be >= 0")
        slots = start[:, None] + np.arange(K)[None, :]
        valid = slots < np.minimum(count[rays], S)[:, None]
        sl = np.minimum(slots, S - 1)
        rr = rays[:, None]
        t0 = np.asarray(segments.t0)[rr, sl]
        t1 = np.asarray(segments.t1)[rr, sl]
        r0 = np.asarray(segments.r0)[rr, sl]
        r1 = np.asarray(segments.r1)[rr, sl]
        return cls(K, vox[rr, sl], t0, t1, r0, r1, valid, rays=rays, start=start)

    # ------------------------------------------------------------------ inputs
    def inputs(self):
        """``points (m, 2K, 3) float32`` (``r0_0, r1_0, r0_1, …``, empty slots zero),
        ``point_valid (m, 2K) uint8`` and the segment flags ``valid (m, K) bool``."""
        pts, pv = assemble_window(self.r0, self.r1, self.valid)
        return pts, pv, self.valid

    @property
    def chord_lengths(self) -> np.ndarray:
        """``(m, K)`` rest chord lengths ``|r1 - r0|`` (0 on empty slots)."""
        return np.linalg.norm(self.r1 - self.r0, axis=2)

    @property
    def rest_length(self) -> np.ndarray:
        """``(m,)`` total rest chord length of each window (the largest ``D_rest``)."""
        return self.chord_lengths.sum(axis=1)

    @property
    def t_first(self) -> np.ndarray:
        """``(m,)`` the window's first entry ``t0`` of slot 0."""
        return self.t0[:, 0]

    @property
    def n_valid(self) -> np.ndarray:
        return self.valid.sum(axis=1)

    @property
    def t_last(self) -> np.ndarray:
        """``(m,)`` the window's last exit ``t1`` (of its last valid slot)."""
        return self.t1[np.arange(len(self)), self.n_valid - 1]

    # ------------------------------------------------------------------ reconstruction
    def reconstruct(self, distance, distance_space="rest") -> Reconstruction:
        """The hit of each window for predicted distances ``distance (m,)`` (module
        docstring: both spaces, clamping)."""
        if distance_space not in DISTANCE_SPACES:
            raise ValueError(f"distance_space must be one of {DISTANCE_SPACES}, got "
                             f"{distance_space!r}")
        m = len(self)
        D = np.asarray(distance, dtype=np.float64).reshape(-1)
        if D.shape != (m,):
            raise ValueError(f"distance must have {m} entries (one per window), got {D.shape}")
        bad = ~np.isfinite(D)
        nbad = int(bad.sum())
        D = np.where(bad, 0.0, D)
        rows = np.arange(m)
        v = self.valid
        if distance_space == "rest":
            L = self.chord_lengths
            cend = np.cumsum(L, axis=1)
            cstart = cend - L
            D = np.clip(D, 0.0, cend[:, -1])
            usable = v & (L > 0)
            cand = usable & (D[:, None] <= cend)
            has = cand.any(axis=1)
            k = np.argmax(cand, axis=1)
            # D above the total (rounding) -> last usable slot; no usable slot -> slot 0
            last_usable = self.K - 1 - np.argmax(usable[:, ::-1], axis=1)
            k = np.where(has, k, np.where(usable.any(axis=1), last_usable, 0))
            Lk = L[rows, k]
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(Lk > 0, (D - cstart[rows, k]) / np.where(Lk > 0, Lk, 1.0), 0.0)
            s = np.clip(s, 0.0, 1.0)
            t0k, t1k = self.t0[rows, k], self.t1[rows, k]
            t = t0k + s * (t1k - t0k)
        else:
            tf, tl = self.t_first, self.t_last
            t = np.clip(tf + D, tf, tl)
            gap = np.maximum(self.t0 - t[:, None], 0.0) + np.maximum(t[:, None] - self.t1, 0.0)
            gap = np.where(v, gap, np.inf)
            k = np.argmin(gap, axis=1)
            t0k, t1k = self.t0[rows, k], self.t1[rows, k]
            tk = np.clip(t, t0k, t1k)  # snap a t in a gap to the nearer segment end
            dt = t1k - t0k
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(dt > 0, (tk - t0k) / np.where(dt > 0, dt, 1.0), 0.0)
            s = np.clip(s, 0.0, 1.0)
            t = tk
        r = self.r0[rows, k] + s[:, None] * (self.r1[rows, k] - self.r0[rows, k])
        return Reconstruction(t=t, k=k.astype(np.int64), s=s, rest_point=r,
                              voxel=self.voxel[rows, k], n_nonfinite=nbad)


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0)


def rest_to_deformed_normal(n_rest, voxel, rest_point, voxel_corners, occupied, resolution):
    """``normalize(J^{-T} n_rest)`` for rest normals ``n_rest (m,3)`` at rest points
    ``rest_point (m,3)`` in occupied voxels ``voxel (m,)``: ``voxel_corners (N,8,3)`` the
    deformed corners of every occupied voxel in the pose (local corner order), or
    ``(B,N,8,3)`` with ``pose_ids`` folded into ``voxel`` as ``(pose, voxel)`` pairs — pass a
    tuple ``(pose_ids, voxel)`` then.  ``occupied (N,3)`` the voxels' integer coordinates.
    The ground truth's formula (module docstring)."""
    C = np.asarray(voxel_corners, dtype=np.float64)
    if isinstance(voxel, tuple):
        pid, vox = (np.asarray(a, dtype=np.int64).reshape(-1) for a in voxel)
        C8 = C[pid, vox]
    else:
        vox = np.asarray(voxel, dtype=np.int64).reshape(-1)
        C8 = C[vox]
    n = np.asarray(n_rest, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(rest_point, dtype=np.float64).reshape(-1, 3)
    occ = np.asarray(occupied, dtype=np.float64)
    uvw = np.clip(p * int(resolution) - occ[vox], 0.0, 1.0)
    J = _jacobian_components(C8, uvw)               # J[d][a] = dy_d / du_a, each (m,)
    Ju, Jv, Jw = ([J[0][a], J[1][a], J[2][a]] for a in range(3))
    cvw, cwu, cuv = _cross(Jv, Jw), _cross(Jw, Ju), _cross(Ju, Jv)
    det = np.einsum("nd,nd->n", np.stack(Ju, axis=1), np.stack(cvw, axis=1))
    sg = np.sign(det)
    n0, n1, n2 = n[:, 0], n[:, 1], n[:, 2]
    m = np.stack([(n0 * cvw[k] + n1 * cwu[k] + n2 * cuv[k]) * sg for k in range(3)], axis=1)
    return _normalize(m)


def _cross(a, b):
    """``a × b`` of vectors given as 3 component arrays, as ``np.cross`` computes it."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _jacobian_components(C8, uvw):
    """The trilinear Jacobian ``J[d][a] = Σ_c C8[:, c, d] ∂w_c/∂u_a`` of voxels with
    corners ``C8 (m,8,3)`` at local ``uvw (m,3)``, as 3×3 component arrays ``(m,)``.

    The same float64 products summed in the same order (corner 0 to 7) as
    ``einsum("ncd,nca->nda", C8, grid.trilinear_weight_grads(uvw))``, whose result it equals
    (tests/test_query.py), in a fraction of its time: ``∂w_c/∂u = ±fv·fw`` etc. with
    ``fu = u`` or ``1 - u`` by the corner's bit (a sign flip is exact)."""
    m = uvw.shape[0]
    Ct = np.ascontiguousarray(np.moveaxis(C8, 0, -1))          # (8, 3, m)
    u, v, w = (np.ascontiguousarray(uvw[:, i]) for i in range(3))
    f = ((1 - u, u), (1 - v, v), (1 - w, w))
    J = np.empty((3, 3, m))
    for c in range(8):
        bits = (c & 1, (c >> 1) & 1, (c >> 2) & 1)
        fu, fv, fw = f[0][bits[0]], f[1][bits[1]], f[2][bits[2]]
        g = (fv * fw, fu * fw, fu * fv)
        for a in range(3):
            ga = g[a] if bits[a] else -g[a]
            for d in range(3):
                if c == 0:
                    np.multiply(Ct[c, d], ga, out=J[d, a])
                else:
                    J[d, a] += Ct[c, d] * ga
    return J


def deformed_normals(normal, recon: Reconstruction, normal_space, voxel_corners, occupied,
                     resolution, pose_ids=None):
    """Deformed unit normals of predicted ``normal (m,3)`` for the hits ``recon``:
    ``normal_space="rest"`` → :func:`rest_to_deformed_normal`, ``"deformed"`` → normalized
    as predicted.  ``pose_ids (m,)`` with ``voxel_corners (B,N,8,3)``."""
    if normal_space not in NORMAL_SPACES:
        raise ValueError(f"normal_space must be one of {NORMAL_SPACES}, got {normal_space!r}")
    nrm = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    if normal_space == "deformed":
        return _normalize(nrm)
    vox = recon.voxel if pose_ids is None else (pose_ids, recon.voxel)
    return rest_to_deformed_normal(nrm, vox, recon.rest_point, voxel_corners, occupied,
                                   resolution)
