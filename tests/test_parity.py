"""The run-parity rule's labels (nif_cl.rt.parity): cell labels by the connected components of
the empty cells, on hand-made grids whose answers are known; segment labels across entry and
exit faces, the outside of the grid exterior, occupied neighbours none."""
import numpy as np
import pytest

from nif_cl.rt.parity import (EXTERIOR, INTERIOR, MAX_RESOLUTION, OCCUPIED, cell_labels,
                              neighbour_cells, segment_labels)


def _shell(R, lo, hi):
    """Occupancy of the faces of the box [lo, hi]^3 of cells (a closed one-cell shell)."""
    occ = np.zeros((R, R, R), bool)
    occ[lo:hi + 1, lo:hi + 1, lo:hi + 1] = True
    occ[lo + 1:hi, lo + 1:hi, lo + 1:hi] = False
    return occ


def test_closed_shell_encloses_interior_cells():
    occ = _shell(8, 1, 6)
    lab = cell_labels(occ)
    assert lab.dtype == np.uint8 and lab.shape == (8, 8, 8)
    assert np.all(lab[occ] == OCCUPIED)
    assert np.all(lab[2:6, 2:6, 2:6] == INTERIOR)              # 4^3 enclosed cells
    assert int((lab == INTERIOR).sum()) == 64
    assert lab[0, 0, 0] == EXTERIOR and lab[7, 3, 3] == EXTERIOR
    # a shell touching the grid boundary still has its outside exterior (the grid is padded)
    lab2 = cell_labels(_shell(6, 0, 5))
    assert int((lab2 == INTERIOR).sum()) == 64 and int((lab2 == EXTERIOR).sum()) == 0


def test_a_hole_or_a_diagonal_gap_connects_inside_and_outside():
    occ = _shell(8, 1, 6)
    occ[1, 3, 3] = False                                        # a hole in one face
    assert int((cell_labels(occ) == INTERIOR).sum()) == 0
    # two interior regions split by a wall are both interior; empty cells that touch only
    # along an edge stay apart (6-connectivity): both enclosed here
    occ = _shell(9, 0, 8)
    occ[4, :, :] = True
    lab = cell_labels(occ)
    assert int((lab == INTERIOR).sum()) == 2 * 3 * 7 * 7
    occ = np.ones((5, 5, 5), bool)
    occ[2, 2, 2] = False                                        # enclosed
    occ[1, 1, 2] = False                                        # touches (2,2,2) along an edge
    lab = cell_labels(occ)
    assert lab[2, 2, 2] == INTERIOR and lab[1, 1, 2] == INTERIOR


def test_bad_grids_are_refused():
    with pytest.raises(ValueError, match=r"\(R, R, R\)"):
        cell_labels(np.zeros((4, 4, 5), bool))
    # a grid above MAX_RESOLUTION (a zero-stride view: nothing allocated)
    big = np.lib.stride_tricks.as_strided(np.zeros(1, bool), (MAX_RESOLUTION + 1,) * 3,
                                          (0, 0, 0))
    with pytest.raises(ValueError, match="up to 512"):
        cell_labels(big)


def test_segment_labels_across_faces():
    occ = _shell(8, 1, 6)
    lab = cell_labels(occ)
    # face f: axis f // 2, towards -1 for even f: triangles 2f, 2f+1 lie on face f
    np.testing.assert_array_equal(neighbour_cells([[3, 3, 3]] * 6, np.arange(6)),
                                  [[2, 3, 3], [4, 3, 3], [3, 2, 3], [3, 4, 3], [3, 3, 2],
                                   [3, 3, 4]])
    ijk = np.array([[1, 3, 3], [1, 3, 3], [0, 3, 3], [6, 3, 3], [1, 1, 1]])
    entry = np.array([0, 1, 0, -1, 2])     # faces 0 (to x=0: exterior), 0, 0 (outside), -, 1
    exit_ = np.array([3, 2, 11, 2, -1])    # faces 1 (to x=2: interior), 1, 5, 1 (x=7), -
    lin, lout = segment_labels(lab, ijk, entry, exit_)
    np.testing.assert_array_equal(lin, [EXTERIOR, EXTERIOR, EXTERIOR, -1, -1])
    # (1,3,3)+x -> (2,3,3) interior; (0,3,3)+z -> (0,3,4) exterior; (6,3,3)+x -> (7,3,3)
    np.testing.assert_array_equal(lout, [INTERIOR, INTERIOR, EXTERIOR, EXTERIOR, -1])
    # an occupied neighbour gives no label: (1,1,1) across face 1 is (2,1,1), a shell cell
    assert segment_labels(lab, [[1, 1, 1]], [3], [-1])[0][0] == -1
