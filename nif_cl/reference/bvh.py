"""Host twin of ``cl/bvh.cl``: Morton codes, the Karras hierarchy, bounds, a ray/box query,
and a brute-force tree checker.

Exactness.  Morton codes are *defined* on float32 arithmetic (``lower + upper``, a
subtraction and a multiplication by a float32 scale; each correctly rounded in OpenCL C 1.2
and in NumPy), so :func:`morton_codes` emulates exactly those float32 operations and matches
the device bit for bit.  Everything after the codes is integer or min/max work, which is
exact.  Boxes are float32 (what the device stores); bounds are computed as float32 min/max,
which is exact, so :func:`check_tree` compares boxes with ``==``.

The hierarchy here is built *top-down* (recursive radix split of the sorted augmented keys
``code << 32 | rank``), a different algorithm from the device's per-node Karras search; both
number the nodes the Karras way (the internal node of a range is indexed by the range end
that it shares with its parent's split), so their outputs must be identical.

Tree arrays (the ``bvh_arrays`` dict, also returned by ``nif_cl.rt.bvh.Bvh.to_host``)::

    num_prims     N
    codes         (N,)  uint32  Morton code of each primitive (primitive order)
    order         (N,)  int32   primitive of Morton rank j (stable: ties by primitive index)
    sorted_codes  (N,)  uint32  codes[order]
    child         (N-1, 2) int32  children of internal node i (node ids; leaf j = N-1+j)
    parent        (2N-1,) int32  parent node id (-1 for the root, node 0)
    lower, upper  (2N-1, 3) float32  node boxes (internal nodes first, then leaves)
"""
from __future__ import annotations

import bisect

import numpy as np

__all__ = [
    "conservative_float32",
    "validate_boxes",
    "centroid_scale",
    "morton_codes",
    "expand_bits10",
    "sort_codes",
    "karras_hierarchy",
    "parents_from_children",
    "node_bounds",
    "build",
    "check_tree",
    "tree_depth",
    "sah_cost",
    "ray_box_interval",
    "closest_box",
    "BOX_REL_EPS",
    "DIR_EPS",
]

#: coordinates beyond this magnitude are rejected (float32 centroid sums stay finite)
COORD_LIMIT = 1e30
#: same constants as cl/bvh_traverse.h
BOX_REL_EPS = 2.0 ** -19
DIR_EPS = 1e-35


def conservative_float32(lowers, uppers):
    """float64 boxes → float32 boxes that contain them.

    Each bound is pushed outward by ``|x| * 2^-23 + 2^-140`` in float64 before rounding to
    nearest, which always lands on the safe side: at most 2 float32 ulp looser for normal
    numbers (a few hundred denormal steps near 0).  Vectorized (cheaper than
    ``np.nextafter`` on the offending entries)."""
    lo64 = np.asarray(lowers, dtype=np.float64)
    hi64 = np.asarray(uppers, dtype=np.float64)
    lo = (lo64 - (np.abs(lo64) * 2.0 ** -23 + 2.0 ** -140)).astype(np.float32)
    hi = (hi64 + (np.abs(hi64) * 2.0 ** -23 + 2.0 ** -140)).astype(np.float32)
    return lo, hi


def validate_boxes(lowers, uppers, what="boxes"):
    """Shape (N,3), finite, ``|x| <= 1e30``, lower <= upper; raises ValueError naming the
    number of bad boxes and the first index."""
    lo = np.asarray(lowers)
    hi = np.asarray(uppers)
    if lo.ndim != 2 or lo.shape[1:] != (3,) or hi.shape != lo.shape:
        raise ValueError(f"{what}: lowers and uppers must both have shape (N, 3); got "
                         f"{lo.shape} and {hi.shape}")
    if lo.size == 0:
        return
    # fast path (a few passes; NaN makes max() NaN, which fails the comparison)
    with np.errstate(invalid="ignore"):
        if (max(np.abs(lo).max(), np.abs(hi).max()) <= COORD_LIMIT) and bool((lo <= hi).all()):
            return
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
              & (np.abs(lo) <= COORD_LIMIT).all(axis=1) & (np.abs(hi) <= COORD_LIMIT).all(axis=1))
        nan_or_big = ~ok
        inverted = ok & (lo > hi).any(axis=1)
    bad = nan_or_big | inverted
    if bad.any():
        idx = np.flatnonzero(bad)
        kinds = []
        if nan_or_big.any():
            kinds.append(f"{int(nan_or_big.sum())} with a NaN, infinite or |x| > 1e30 coordinate")
        if inverted.any():
            kinds.append(f"{int(inverted.sum())} with lower > upper")
        raise ValueError(f"{what}: {idx.size} bad box(es) ({'; '.join(kinds)}); first at "
                         f"index {int(idx[0])}: lower={lo[idx[0]].tolist()} upper={hi[idx[0]].tolist()}")


def centroid_scale(lowers32, uppers32):
    """``(smin, scale)`` float32 (3,) vectors of the Morton normalization: ``smin`` = min of
    ``lower + upper`` (float32), ``scale = 1024 / (smax - smin)`` in float32, 0 on a flat
    axis (every code then uses cell 0 on that axis)."""
    lo = np.asarray(lowers32, dtype=np.float32)
    hi = np.asarray(uppers32, dtype=np.float32)
    s = lo + hi
    smin = s.min(axis=0)
    smax = s.max(axis=0)
    return smin, scale_from_bounds(smin, smax)


def scale_from_bounds(smin, smax):
    """float32 ``1024/(smax-smin)`` per axis, 0 where the extent is 0 (shared with the host
    wrapper so both use the same float32 value)."""
    ext = (np.asarray(smax, np.float32) - np.asarray(smin, np.float32)).astype(np.float32)
    scale = np.zeros(3, dtype=np.float32)
    nz = ext > 0
    scale[nz] = np.float32(1024.0) / ext[nz]
    return scale


def expand_bits10(v):
    """The 10 low bits of each uint32 spread to every third bit."""
    v = np.asarray(v, dtype=np.uint32) & np.uint32(0x3FF)
    v = (v | (v << np.uint32(16))) & np.uint32(0x030000FF)
    v = (v | (v << np.uint32(8))) & np.uint32(0x0300F00F)
    v = (v | (v << np.uint32(4))) & np.uint32(0x030C30C3)
    v = (v | (v << np.uint32(2))) & np.uint32(0x09249249)
    return v


def morton_codes(lowers32, uppers32):
    """30-bit Morton codes (uint32) of the box centroids, bit-exact with ``bvh_morton``."""
    lo = np.asarray(lowers32, dtype=np.float32)
    hi = np.asarray(uppers32, dtype=np.float32)
    if lo.shape[0] == 0:
        return np.zeros(0, dtype=np.uint32)
    smin, scale = centroid_scale(lo, hi)
    s = lo + hi                                   # float32, like the device
    q = (s - smin) * scale                        # float32 sub, float32 mul
    cell = np.minimum(q.astype(np.uint32), np.uint32(1023))
    return ((expand_bits10(cell[:, 0]) << np.uint32(2)) | (expand_bits10(cell[:, 1]) << np.uint32(1))
            | expand_bits10(cell[:, 2])).astype(np.uint32)


def sort_codes(codes):
    """Stable ascending order of the codes: ties keep primitive order."""
    return np.argsort(np.asarray(codes, dtype=np.uint32), kind="stable").astype(np.int32)


def karras_hierarchy(sorted_codes):
    """Children ``(N-1, 2)`` int32 of the Karras tree over the sorted codes, built top-down."""
    codes = np.asarray(sorted_codes, dtype=np.uint32)
    n = codes.shape[0]
    child = np.full((max(n - 1, 0), 2), -1, dtype=np.int32)
    if n < 2:
        return child
    keys = [(int(c) << 32) | r for r, c in enumerate(codes.tolist())]
    if any(keys[r] >= keys[r + 1] for r in range(n - 1)):
        raise ValueError("karras_hierarchy: codes must be sorted ascending")
    first_leaf = n - 1
    stack = [(0, 0, n - 1)]                      # (node id, first rank, last rank)
    while stack:
        node, a, b = stack.pop()
        x = keys[a] ^ keys[b]
        p = x.bit_length() - 1                   # highest differing bit
        threshold = ((keys[a] >> p) | 1) << p    # first key with that bit set
        gamma = bisect.bisect_left(keys, threshold, a, b + 1) - 1
        left = first_leaf + gamma if gamma == a else gamma
        right = first_leaf + gamma + 1 if gamma + 1 == b else gamma + 1
        child[node] = (left, right)
        if gamma != a:
            stack.append((gamma, a, gamma))
        if gamma + 1 != b:
            stack.append((gamma + 1, gamma + 1, b))
    return child


def parents_from_children(child, n):
    """Parent of every node (-1 for the root)."""
    parent = np.full(max(2 * n - 1, 0), -1, dtype=np.int32)
    if n >= 2:
        ids = np.arange(n - 1, dtype=np.int32)
        parent[child[:, 0]] = ids
        parent[child[:, 1]] = ids
    return parent


def node_bounds(child, order, lowers32, uppers32):
    """Exact float32 node boxes: leaves from the primitives, internal nodes the union."""
    lo_p = np.asarray(lowers32, dtype=np.float32)
    hi_p = np.asarray(uppers32, dtype=np.float32)
    n = lo_p.shape[0]
    lower = np.empty((max(2 * n - 1, 0), 3), dtype=np.float32)
    upper = np.empty_like(lower)
    if n == 0:
        return lower, upper
    lower[n - 1:] = lo_p[order]
    upper[n - 1:] = hi_p[order]
    if n >= 2:
        # Karras ids are not topologically ordered: go children-first (post-order)
        post = _postorder_internal(child, n)
        for i in post:
            a, b = child[i]
            lower[i] = np.minimum(lower[a], lower[b])
            upper[i] = np.maximum(upper[a], upper[b])
    return lower, upper


def _postorder_internal(child, n):
    """Internal node ids, every node after its internal children."""
    out = []
    stack = [(0, False)]
    while stack:
        node, done = stack.pop()
        if done:
            out.append(node)
            continue
        stack.append((node, True))
        for c in child[node]:
            if c < n - 1:
                stack.append((int(c), False))
    return out


def build(lowers32, uppers32):
    """The whole reference LBVH over float32 boxes, as a ``bvh_arrays`` dict."""
    lo = np.asarray(lowers32, dtype=np.float32)
    hi = np.asarray(uppers32, dtype=np.float32)
    validate_boxes(lo, hi)
    n = lo.shape[0]
    codes = morton_codes(lo, hi)
    order = sort_codes(codes)
    sorted_codes = codes[order]
    child = karras_hierarchy(sorted_codes)
    parent = parents_from_children(child, n)
    lower, upper = node_bounds(child, order, lo, hi)
    return dict(num_prims=n, codes=codes, order=order, sorted_codes=sorted_codes, child=child,
                parent=parent, lower=lower, upper=upper)


def _fail(msg):
    raise AssertionError("check_tree: " + msg)


def check_tree(bvh_arrays, lowers, uppers):
    """Brute-force structural check; raises AssertionError with a reason.

    Checks: every primitive reachable exactly once from the root (no node twice, every node
    reached), parent links consistent, leaf boxes equal to the primitives' boxes and each
    internal box exactly the union of its children's (so it bounds them; float32 min/max
    are exact, hence ``==``).  ``lowers``/``uppers`` are the float32 boxes the tree was
    built or refitted from.  The walk is a plain loop over node ids; the box checks are
    vectorized (a 30 k-leaf tree checks in well under a second).
    """
    t = bvh_arrays
    n = int(t["num_prims"])
    lo_p = np.asarray(lowers, dtype=np.float32)
    hi_p = np.asarray(uppers, dtype=np.float32)
    if lo_p.shape != (n, 3) or hi_p.shape != (n, 3):
        _fail(f"expected ({n}, 3) primitive boxes, got {lo_p.shape} and {hi_p.shape}")
    if n == 0:
        return
    lower = np.asarray(t["lower"], dtype=np.float32)
    upper = np.asarray(t["upper"], dtype=np.float32)
    child = np.asarray(t["child"]).reshape(-1, 2).astype(np.int64)
    parent = np.asarray(t["parent"]).astype(np.int64)
    order = np.asarray(t["order"]).astype(np.int64)
    m = 2 * n - 1
    if lower.shape != (m, 3) or upper.shape != (m, 3):
        _fail(f"node boxes must be ({m}, 3), got {lower.shape} and {upper.shape}")
    if child.shape != (n - 1, 2) or parent.shape != (m,) or order.shape != (n,):
        _fail(f"child {child.shape} / parent {parent.shape} / order {order.shape} have wrong shapes")
    if parent[0] != -1:
        _fail(f"root parent is {parent[0]}, expected -1")
    if n > 1:
        bad = np.flatnonzero((child < 0).any(axis=1) | (child >= m).any(axis=1))
        if bad.size:
            _fail(f"node {bad[0]} has a child out of range: {child[bad[0]].tolist()}")
    if ((order < 0) | (order >= n)).any():
        _fail("a leaf holds a primitive index out of range")
    # reachability: each node exactly once from the root
    seen = np.zeros(m, dtype=np.int64)
    ch = child.tolist()
    stack = [0]
    first_leaf = n - 1
    while stack:
        k = stack.pop()
        seen[k] += 1
        if seen[k] > 1:
            _fail(f"node {k} reached twice (not a tree)")
        if k < first_leaf:
            stack.extend(ch[k])
    if not (seen == 1).all():
        _fail(f"{int((seen == 0).sum())} node(s) unreachable from the root")
    prim_count = np.bincount(order, minlength=n)
    if not (prim_count == 1).all():
        p = int(np.flatnonzero(prim_count != 1)[0])
        _fail(f"primitive {p} is held by {int(prim_count[p])} leaves (expected exactly 1)")
    if n > 1:
        ids = np.arange(n - 1)
        for side in (0, 1):
            badp = np.flatnonzero(parent[child[:, side]] != ids)
            if badp.size:
                k = int(badp[0])
                _fail(f"child {child[k, side]} of node {k} has parent {parent[child[k, side]]}")
    # boxes
    leaf_ok = (lower[first_leaf:] == lo_p[order]).all(axis=1) & (upper[first_leaf:] == hi_p[order]).all(axis=1)
    if not leaf_ok.all():
        j = int(np.flatnonzero(~leaf_ok)[0])
        p = int(order[j])
        _fail(f"leaf {first_leaf + j} box {lower[first_leaf + j]}..{upper[first_leaf + j]} != "
              f"primitive {p} box {lo_p[p]}..{hi_p[p]}")
    if n > 1:
        ulo = np.minimum(lower[child[:, 0]], lower[child[:, 1]])
        uhi = np.maximum(upper[child[:, 0]], upper[child[:, 1]])
        ok = (lower[: n - 1] == ulo).all(axis=1) & (upper[: n - 1] == uhi).all(axis=1)
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            _fail(f"node {k} box {lower[k]}..{upper[k]} is not the union {ulo[k]}..{uhi[k]} "
                  f"of its children")


def tree_depth(child, n):
    """Largest number of edges from the root to a leaf (0 for N <= 1)."""
    if n <= 1:
        return 0
    depth = np.zeros(2 * n - 1, dtype=np.int64)
    best = 0
    stack = [0]
    while stack:
        k = stack.pop()
        if k < n - 1:
            for c in child[k]:
                depth[c] = depth[k] + 1
                best = max(best, int(depth[c]))
                stack.append(int(c))
    return best


def sah_cost(lower, upper, n, c_trav=1.0, c_isect=1.0):
    """SAH cost of a tree: ``(c_trav * sum_internal A + c_isect * sum_leaves A) / A(root)``
    with ``A`` the box surface area (float64).  0 for N == 0; for a flat root (area 0) the
    areas are replaced by the box's half-perimeter sum so the figure stays finite."""
    if n == 0:
        return 0.0
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    e = hi - lo
    area = 2.0 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0])
    if area[0] <= 0:
        area = e.sum(axis=1)
        if area[0] <= 0:
            return float(c_trav * (n - 1) + c_isect * n)
    return float((c_trav * area[: n - 1].sum() + c_isect * area[n - 1:].sum()) / area[0])


# ------------------------------------------------------------------ ray/box query twin

def ray_box_interval(lower, upper, origins, directions, root_lower=None, root_upper=None):
    """Float64 twin of ``bvh_box_hit`` before clipping: ``(t_near, t_far)`` of each ray
    against each box (``(n_rays, n_boxes)``), with the same conservative enlargement and the
    same treatment of zero direction components (replaced by ``±DIR_EPS``).

    The enlargement is per ray: ``e = BOX_REL_EPS * (max |root box coordinate| +
    max |origin coordinate|)``; the root box defaults to the union of the given boxes (what
    the BVH's root holds)."""
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    rl = lo.min(axis=0) if root_lower is None else np.asarray(root_lower, dtype=np.float64)
    ru = hi.max(axis=0) if root_upper is None else np.asarray(root_upper, dtype=np.float64)
    s = max(np.abs(rl).max(), np.abs(ru).max())
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    e = BOX_REL_EPS * (s + np.abs(o).max(axis=1))[:, None, None]
    d = np.where(np.abs(d) >= DIR_EPS, d, np.where(np.signbit(d), -DIR_EPS, DIR_EPS))
    inv = (1.0 / d)[:, None, :]
    a = (lo[None] - e - o[:, None, :]) * inv
    b = (hi[None] + e - o[:, None, :]) * inv
    return np.minimum(a, b).max(axis=2), np.maximum(a, b).min(axis=2)


def closest_box(lower, upper, origins, directions, tmin=0.0, tmax=np.inf):
    """Brute-force twin of ``bvh_query_closest``: the smallest entry ``max(t_near, tmin)``
    over boxes whose interval overlaps ``(tmin, tmax)`` with entry ``< tmax``; returns
    ``(t (n,), prim (n,))``, inf/-1 on a miss, ties to the lowest primitive index."""
    o = np.asarray(origins, dtype=np.float64)
    n = o.shape[0]
    tmin = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))[:, None]
    tmax = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))[:, None]
    if np.asarray(lower).shape[0] == 0:
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    tn, tf = ray_box_interval(lower, upper, o, directions)
    tn = np.maximum(tn, tmin)
    tf = np.minimum(tf, tmax)
    ok = (tn <= tf) & (tn < tmax)
    tt = np.where(ok, tn, np.inf)
    prim = np.argmin(tt, axis=1)
    t = tt[np.arange(n), prim]
    prim = np.where(np.isfinite(t), prim, -1)
    return t, prim


WIDE_EMPTY = 0x7FFFFFFF


def pack_wide(nodes, n):
    """Float64/int twin of ``cl/traverse.cl``'s ``pack_wide``: the 4-wide records of a tree
    with ``n >= 2`` primitives from its node array ``nodes (2*(2n-1), 4)`` float32 (the
    ``cl/bvh.cl`` layout: node k at rows 2k, 2k+1, the children / primitive as int bits in
    column 3).  Returns ``(boxes (n-1, 6, 4) float32, ids (n-1, 4) int32)``: for binary
    internal node k, slot j's lo.x, lo.y, lo.z, hi.x, hi.y, hi.z and its id (internal node
    index, ``~primitive`` for a leaf, :data:`WIDE_EMPTY`), the slots being k's children with
    an internal child replaced by its two children."""
    nd = np.asarray(nodes, dtype=np.float32).reshape(-1, 4)
    bits = nd.view(np.int32)
    first_leaf = n - 1
    boxes = np.zeros((n - 1, 6, 4), np.float32)
    ids = np.full((n - 1, 4), WIDE_EMPTY, np.int32)
    for k in range(n - 1):
        slots = []
        for s in range(2):
            g = int(bits[2 * k + s, 3])
            if g < first_leaf:
                slots += [int(bits[2 * g, 3]), int(bits[2 * g + 1, 3])]
            else:
                slots.append(g)
        for j, g in enumerate(slots):
            lo, hi = nd[2 * g, :3], nd[2 * g + 1, :3]
            boxes[k, :3, j] = lo
            boxes[k, 3:, j] = hi
            ids[k, j] = ~int(bits[2 * g, 3]) if g >= first_leaf else g
    return boxes, ids
