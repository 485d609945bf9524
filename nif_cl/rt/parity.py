"""The run-parity hit rule (docs/design.md §13 "Parity rule"): where the rest voxel grid
encloses empty space, a ray that goes from an exterior empty cell into an interior one (or
back) through occupied voxels crossed the surface there, even when the network said "miss"
in every window of those voxels.

* **Cell labels** (:func:`cell_labels`): every rest cell is ``OCCUPIED``, ``EXTERIOR`` (an
  empty cell face-connected through empty cells to the outside of the grid) or
  ``INTERIOR`` (an empty cell the occupied voxels enclose).  Computed once from the voxel
  occupancy (a connected-component labelling of the empty cells), in rest space, so they
  hold for every pose.
* **Segment labels** (:func:`segment_labels`): a segment entered through a face whose
  neighbour cell is empty gets that cell's label as ``label_in`` (else ``-1``); a segment
  left through a face whose neighbour cell is empty gets ``label_out`` (else ``-1``).
  Cells outside the grid are exterior.  Pure functions of the segment (its voxel and its
  entry / exit face triangles), so the query engine (``cl/query.cl``) and its twin
  (:mod:`nif_cl.reference.query`) compute the same.
* **The rule** (K = 1 windows, in ray order, after the threshold rule): a window whose
  segment has ``label_in >= 0`` starts a run (its label remembered, its best candidate
  forgotten); every window below the threshold whose reconstructed hit lies in
  ``(tmin, tmax)`` is a candidate, the run keeping its candidate of largest ``p(hit)``
  (the first on ties); a window whose segment has ``label_out >= 0`` ends the run, and
  when the run's label and ``label_out`` differ and the run has a candidate, the ray is
  decided there with that candidate.  On a mesh that encloses no empty cell (thin parts,
  open surfaces, a low resolution) the rule never fires.

Measured (``bench/interior_rule.py``, README "Accuracy work").
"""
from __future__ import annotations

import numpy as np

__all__ = ["EXTERIOR", "INTERIOR", "OCCUPIED", "MAX_RESOLUTION", "cell_labels",
           "segment_labels", "neighbour_cells"]

EXTERIOR, INTERIOR, OCCUPIED = 0, 1, 2
#: largest grid resolution the rule supports (its label grid is one byte a cell on the device)
MAX_RESOLUTION = 512


def cell_labels(occupancy) -> np.ndarray:
    """``(R, R, R) uint8`` labels (module docstring) of a boolean occupancy grid."""
    from scipy import ndimage

    occ = np.asarray(occupancy, dtype=bool)
    if occ.ndim != 3 or len(set(occ.shape)) != 1:
        raise ValueError(f"occupancy must be an (R, R, R) grid, got shape {occ.shape}")
    R = occ.shape[0]
    if R > MAX_RESOLUTION:
        raise ValueError(f"the parity rule supports resolutions up to {MAX_RESOLUTION}, got {R}")
    # pad with one layer of empty cells: the outside of the grid is one exterior component
    empty = np.pad(~occ, 1, constant_values=True)
    comp, _ = ndimage.label(empty)          # 6-connectivity (the default structure)
    outside = comp[0, 0, 0]
    lab = np.where(comp[1:-1, 1:-1, 1:-1] == outside, EXTERIOR, INTERIOR).astype(np.uint8)
    lab[occ] = OCCUPIED
    return lab


def neighbour_cells(ijk, face):
    """Rest cells across local face ``face`` (0..5: axis ``face // 2``, towards ``-1`` for
    an even face, ``+1`` for an odd one) of cells ``ijk (m, 3)``: ``(m, 3) int64``."""
    n = np.array(ijk, dtype=np.int64, copy=True).reshape(-1, 3)
    f = np.asarray(face, dtype=np.int64).reshape(-1)
    n[np.arange(n.shape[0]), f // 2] += np.where(f % 2 == 1, 1, -1)
    return n


def _label_at(lab, cells):
    R = lab.shape[0]
    inside = np.all((cells >= 0) & (cells < R), axis=1)
    out = np.full(cells.shape[0], EXTERIOR, np.int64)
    c = cells[inside]
    out[inside] = lab[c[:, 0], c[:, 1], c[:, 2]]
    return out


def segment_labels(lab, ijk, entry_tri, exit_tri):
    """``(label_in, label_out)`` int arrays of segments in rest cells ``ijk (m, 3)`` with
    local entry / exit face triangles ``entry_tri, exit_tri (m,)`` (``2f + t``; ``-1``: the
    segment starts / ends inside its voxel): the label of the empty cell across the entry /
    exit face, ``-1`` when there is none (no face, or the neighbour is occupied)."""
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    out = []
    for tri in (entry_tri, exit_tri):
        tri = np.asarray(tri, dtype=np.int64).reshape(-1)
        res = np.full(tri.shape[0], -1, np.int64)
        has = tri >= 0
        if has.any():
            lb = _label_at(lab, neighbour_cells(ijk[has], tri[has] // 2))
            res[has] = np.where(lb == OCCUPIED, -1, lb)
        out.append(res)
    return out[0], out[1]
