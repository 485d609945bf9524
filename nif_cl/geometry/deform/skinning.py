"""Linear blend skinning (:class:`LinearBlendSkinning`) over a small bone hierarchy, with
its skinning weights."""
from __future__ import annotations

import math

import numpy as np

from .base import Deformation, Parameter, _positive, _register, _rodrigues

__all__ = ["LinearBlendSkinning"]


_BBW_CACHE: dict = {}  # (heads, tails, resolution) -> lattice weights; bbw is ~1 s


@_register
class LinearBlendSkinning(Deformation):
    """Linear blend skinning over a small bone hierarchy.

    Bones are rest-space segments ``heads[b] → tails[b]`` with ``parents[b] < b`` (−1 for a
    root).  Bone b has one joint at its head, rotating by the parameter ``joint{b}`` (radians,
    box ``±max_angle``, default 60°) about the fixed rest-space unit ``axes[b]``; forward
    kinematics composes in rest space: ``T_b = T_parent ∘ Rot(heads[b], axes[b], θ_b)``, i.e.
    ``R_b = R_p Q_b`` and ``t_b = R_p (h_b − Q_b h_b) + t_p``.
    Default: a chain of 3 equal bones along z through the cube's centre
    ((½,½,0)→(½,½,⅓)→(½,½,⅔)→(½,½,1)), each joint about the x axis (the chain bends in the
    y–z plane; the root joint at z = 0 turns the whole object).

    ``y = Σ_b w_b(x)(R_b x + t_b)`` and ``J = Σ_b w_b R_b + Σ_b (R_b x + t_b) ⊗ ∇w_b``.

    Weights (``weights=``):

    * ``"distance"`` (default): ``w_b = softmax_b(−dist(x, bone_b)² / (2σ²))`` with
      ``σ = falloff`` (default 0.25 cube units): smooth (C¹: the squared distance to a
      segment is C¹), positive, summing to one, largest on the nearest bone; for a straight
      chain the blend across a joint depends only on the distance along the chain.

    Why these defaults (measured on a 21³ grid of the cube × a 5×5 grid of the two inner
    joint angles): a cube-filling object is about as thick (1) as the whole chain is long,
    so sharp weights or large angles collapse the inner side of a joint.  σ = 0.25 with
    ±60° never folds there (min det J 0.08); σ = 0.3 with ±90° just folds (min det −0.008);
    σ = 0.1 with ±90° folds badly (over 100 random poses, 2.5 % of random cube points are
    inverted and 71 % of the poses fold somewhere).
    Pass ``max_angle=math.pi / 2`` for the ±90° box with thin objects.
    * ``"bbw"``: libigl's bounded biharmonic weights (``igl.bbw``, partition of unity) on a
      regular lattice of ``bbw_resolution³`` points over ``[0,1]³`` split into 6 tetrahedra
      per cell; the lattice must have vertices exactly on every bone (default 13: steps of
      1/12 hit ½, ⅓ and ⅔).  Between lattice points the weights are interpolated
      trilinearly (then renormalized), and clamped to the boundary outside the cube, so the
      map is continuous but its Jacobian jumps across lattice cell faces.  The weights are
      1 along each bone up to its joint, i.e. sharper than the distance weights: on the
      default chain they fold the cube from about ±60° (min det J −0.09), not at ±45°
      (min det 0.08).  Computed once per (bones, resolution) and cached (~1 s at 13³).

    At zero angles every bone is the identity, so the map is the identity.  Large angles
    fold the inner side of a joint (LBS collapse); ``is_inverted`` finds it.
    Inverse: damped Newton from the dominant-bone guess (for each bone b the candidate
    ``R_bᵀ(y − t_b)``, choosing the bone with the largest own weight at its candidate).
    """

    name = "lbs"

    def __init__(self, heads=None, tails=None, parents=None, axes=None, max_angle=math.pi / 3,
                 falloff=0.25, weights="distance", bbw_resolution=13):
        if heads is None and tails is None:
            heads = [[0.5, 0.5, 0.0], [0.5, 0.5, 1.0 / 3.0], [0.5, 0.5, 2.0 / 3.0]]
            tails = [[0.5, 0.5, 1.0 / 3.0], [0.5, 0.5, 2.0 / 3.0], [0.5, 0.5, 1.0]]
        if heads is None or tails is None:
            raise ValueError("LinearBlendSkinning: give both heads and tails (or neither)")
        self.heads = np.array(heads, dtype=np.float64)
        self.tails = np.array(tails, dtype=np.float64)
        if self.heads.ndim != 2 or self.heads.shape[1] != 3 or self.heads.shape[0] < 1:
            raise ValueError(f"LinearBlendSkinning: heads must be (nb, 3), got {self.heads.shape}")
        nb = self.heads.shape[0]
        if self.tails.shape != (nb, 3):
            raise ValueError(
                f"LinearBlendSkinning: tails must be ({nb}, 3), got {self.tails.shape}")
        if not (np.all(np.isfinite(self.heads)) and np.all(np.isfinite(self.tails))):
            raise ValueError("LinearBlendSkinning: bone heads/tails must be finite")
        self.edges = self.tails - self.heads
        self.len2 = (self.edges ** 2).sum(-1)
        if np.any(self.len2 <= 1e-18):
            raise ValueError(
                f"LinearBlendSkinning: bone {int(np.argmax(self.len2 <= 1e-18))} has zero length")
        if parents is None:
            parents = [-1] + list(range(nb - 1))
        self.parents = [int(p) for p in parents]
        if len(self.parents) != nb:
            raise ValueError(f"LinearBlendSkinning: parents must have {nb} entries")
        for b, p in enumerate(self.parents):
            if not -1 <= p < b:
                raise ValueError(
                    f"LinearBlendSkinning: parents[{b}] = {p}; each parent must come before "
                    f"its child (or be -1)")
        if axes is None:
            axes = [[1.0, 0.0, 0.0]] * nb
        ax = np.array(axes, dtype=np.float64)
        if ax.shape != (nb, 3) or not np.all(np.isfinite(ax)):
            raise ValueError(f"LinearBlendSkinning: axes must be ({nb}, 3) finite, got {ax.shape}")
        n = np.linalg.norm(ax, axis=1)
        if np.any(n < 1e-12):
            raise ValueError("LinearBlendSkinning: joint axes must be non-zero")
        self.axes = ax / n[:, None]
        self.max_angle = _positive(max_angle, "max_angle")
        self.falloff = _positive(falloff, "falloff")
        if weights not in ("distance", "bbw"):
            raise ValueError(
                f"LinearBlendSkinning: weights must be 'distance' or 'bbw', got {weights!r}")
        self.weights = weights
        self.bbw_resolution = int(bbw_resolution)
        self._lattice_w = None
        if weights == "bbw":
            key = (self.heads.tobytes(), self.tails.tobytes(), self.bbw_resolution)
            if key not in _BBW_CACHE:
                _BBW_CACHE[key] = self._compute_bbw()
            self._lattice_w = _BBW_CACHE[key]
        self._parameters = tuple(
            Parameter(f"joint{b}", -self.max_angle, self.max_angle, 0.0) for b in range(nb)
        )

    @property
    def n_bones(self) -> int:
        return self.heads.shape[0]

    def identity_theta(self):
        return np.zeros(self.n_bones)

    def _args(self):
        return {"heads": self.heads.tolist(), "tails": self.tails.tolist(),
                "parents": list(self.parents), "axes": self.axes.tolist(),
                "max_angle": self.max_angle, "falloff": self.falloff,
                "weights": self.weights, "bbw_resolution": self.bbw_resolution}

    # ---- bounded biharmonic weights on a lattice --------------------------------------
    def _compute_bbw(self):
        import igl

        n = self.bbw_resolution
        if n < 3:
            raise ValueError(f"LinearBlendSkinning: bbw_resolution must be >= 3, got {n}")
        g = np.arange(n, dtype=np.float64) / (n - 1)
        V = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        V = np.ascontiguousarray(V)
        idx = np.arange(n ** 3, dtype=np.int64).reshape(n, n, n)
        c = [idx[i:n - 1 + i, j:n - 1 + j, k:n - 1 + k].ravel()
             for k in (0, 1) for j in (0, 1) for i in (0, 1)]  # corner dx + 2dy + 4dz
        # Kuhn split of each cell into 6 tetrahedra along the 0→7 diagonal (consistent
        # across neighbouring cells, so the mesh is conforming).
        tets = []
        for path in ((1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)):
            tets.append(np.stack([c[0], c[path[0]], c[path[1]], c[7]], axis=1))
        T = np.concatenate(tets, axis=0)
        e = V[T[:, 1:]] - V[T[:, :1]]
        neg = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) < 0
        T[neg] = T[neg][:, [0, 2, 1, 3]]  # orient every tetrahedron positively
        T = np.ascontiguousarray(T, dtype=np.int64)
        nb = self.n_bones
        C = np.ascontiguousarray(np.concatenate([self.heads, self.tails], axis=0))
        BE = np.ascontiguousarray(np.stack([np.arange(nb), np.arange(nb) + nb], axis=1),
                                  dtype=np.int64)
        empty = np.zeros((0, 0), dtype=np.int64)
        try:
            b, bc = igl.boundary_conditions(V, T, C, np.zeros(0, dtype=np.int64), BE, empty, empty)
        except Exception as exc:  # libigl throws on bones with no lattice vertex on them
            raise ValueError(
                f"LinearBlendSkinning(weights='bbw'): libigl boundary_conditions failed "
                f"({exc}); the lattice (bbw_resolution={n}) needs vertices exactly on every bone"
            ) from exc
        bc = np.asarray(bc, dtype=np.float64)
        if bc.shape[1] != nb or np.any(bc.max(axis=0) < 1.0):
            raise ValueError(
                f"LinearBlendSkinning(weights='bbw'): some bone has no lattice vertex on it "
                f"(bbw_resolution={n}); choose a resolution whose lattice hits every bone")
        W = igl.bbw(V, T, np.ascontiguousarray(b, dtype=np.int64), np.ascontiguousarray(bc),
                    partition_unity=True)
        W = np.clip(np.asarray(W, dtype=np.float64), 0.0, None)
        s = W.sum(axis=1, keepdims=True)
        if not np.all(np.isfinite(W)) or np.any(s <= 0):
            raise ValueError(
                "LinearBlendSkinning(weights='bbw'): igl.bbw returned unusable weights")
        return (W / s).reshape(n, n, n, nb)

    # ---- weights ----------------------------------------------------------------------
    def _weights_distance(self, x):
        rel = x[..., None, :] - self.heads  # (..., nb, 3)
        s = np.clip((rel * self.edges).sum(-1) / self.len2, 0.0, 1.0)
        off = rel - s[..., None] * self.edges  # x − closest point on the bone
        inv = 1.0 / (self.falloff * self.falloff)
        logit = -0.5 * inv * (off * off).sum(-1)
        logit = logit - logit.max(axis=-1, keepdims=True)
        w = np.exp(logit)
        w /= w.sum(axis=-1, keepdims=True)
        gl = -inv * off  # ∇ logit_b
        gw = w[..., None] * (gl - (w[..., None] * gl).sum(axis=-2, keepdims=True))
        return w, gw

    def _weights_bbw(self, x):
        L = self._lattice_w
        n = L.shape[0]
        inside = (x >= 0.0) & (x <= 1.0)
        u = np.clip(x, 0.0, 1.0) * (n - 1)
        i = np.clip(np.floor(u), 0, n - 2).astype(np.int64)
        f = u - i
        w = 0.0
        gw = np.zeros(x.shape[:-1] + (L.shape[-1], 3))
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    fx = f[..., 0] if dx else 1.0 - f[..., 0]
                    fy = f[..., 1] if dy else 1.0 - f[..., 1]
                    fz = f[..., 2] if dz else 1.0 - f[..., 2]
                    Wc = L[i[..., 0] + dx, i[..., 1] + dy, i[..., 2] + dz]  # (..., nb)
                    w = w + (fx * fy * fz)[..., None] * Wc
                    sx = 1.0 if dx else -1.0
                    sy = 1.0 if dy else -1.0
                    sz = 1.0 if dz else -1.0
                    gw[..., 0] += (sx * fy * fz)[..., None] * Wc
                    gw[..., 1] += (fx * sy * fz)[..., None] * Wc
                    gw[..., 2] += (fx * fy * sz)[..., None] * Wc
        gw *= (n - 1) * inside[..., None, :]
        # renormalize (the lattice rows sum to one, so this only removes round-off); the
        # quotient rule keeps the gradient consistent.
        S = w.sum(axis=-1, keepdims=True)
        gS = gw.sum(axis=-2, keepdims=True)
        w = w / S
        gw = (gw - w[..., None] * gS) / S[..., None]
        return w, gw

    def _weights(self, x):
        """Weights ``(..., nb)`` and their gradients ``(..., nb, 3)`` at rest points."""
        if x.ndim == 3 and x.shape[0] > 1 and x.strides[0] == 0:  # shared points
            w, gw = self._weights(x[:1])
            return (np.broadcast_to(w, x.shape[:-1] + w.shape[-1:]),
                    np.broadcast_to(gw, x.shape[:-1] + gw.shape[-2:]))
        if self.weights == "bbw":
            return self._weights_bbw(x)
        return self._weights_distance(x)

    def bone_weights(self, x) -> np.ndarray:
        """Skinning weights ``(..., nb)`` at rest points ``x (..., 3)``."""
        xb, shape = self._points(x, "x", 1, False)
        return np.array(self._weights(xb[0])[0]).reshape(shape[:-1] + (self.n_bones,))

    # ---- kinematics -------------------------------------------------------------------
    def bone_transforms(self, th):
        """Per-pose bone transforms ``R (B, nb, 3, 3)``, ``t (B, nb, 3)`` for ``th (B, nb)``."""
        Q = _rodrigues(self.axes, th)
        B, nb = th.shape
        R = np.empty((B, nb, 3, 3))
        t = np.empty((B, nb, 3))
        for b in range(nb):
            h = self.heads[b]
            local_t = h - Q[:, b] @ h
            p = self.parents[b]
            if p < 0:
                R[:, b] = Q[:, b]
                t[:, b] = local_t
            else:
                R[:, b] = R[:, p] @ Q[:, b]
                t[:, b] = np.einsum("bij,bj->bi", R[:, p], local_t) + t[:, p]
        return R, t

    def _forward(self, x, th):
        R, t = self.bone_transforms(th)
        w, _ = self._weights(x)
        X = np.einsum("bkij,bnj->bnki", R, x) + t[:, None]
        return np.einsum("bnk,bnki->bni", w, X)

    def _jacobian(self, x, th):
        R, t = self.bone_transforms(th)
        w, gw = self._weights(x)
        X = np.einsum("bkij,bnj->bnki", R, x) + t[:, None]
        return np.einsum("bnk,bkij->bnij", w, R) + np.einsum("bnki,bnkj->bnij", X, gw)

    def _inverse(self, y, th, tol, max_iter):
        R, t = self.bone_transforms(th)
        B, N = y.shape[:2]
        nb = self.n_bones
        cand = np.einsum("bkji,bnkj->bnki", R, y[:, :, None, :] - t[:, None])  # (B,N,nb,3)
        w, _ = self._weights(cand.reshape(B, N * nb, 3))
        own = np.einsum("bnkk->bnk", w.reshape(B, N, nb, nb))
        best = np.argmax(own, axis=-1)
        x0 = np.take_along_axis(cand, best[..., None, None], axis=2)[:, :, 0]
        return self._newton(y, th, x0, tol, max_iter)


