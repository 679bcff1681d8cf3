"""StickyWindows: the same Jacobian, a pattern that survives small time shifts across knots."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from kls_fusion.estimation.spline.trajectory import StickyWindows, spline_columns


def _dense(cols: np.ndarray, vals: np.ndarray, n_cols: int) -> np.ndarray:
    n, rows, w = vals.shape
    r = np.repeat(np.arange(n * rows), w)
    c = np.repeat(cols[:, None, :], rows, axis=1).reshape(-1)
    return sp.coo_matrix((vals.reshape(-1), (r, c)), shape=(n * rows, n_cols)).toarray()


def _jac(start: np.ndarray, order: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(start.shape[0], 2, order * 3))


def _pattern(cols: np.ndarray, vals: np.ndarray) -> set[tuple[int, int, int]]:
    n, rows, w = vals.shape
    return {(i, j, int(cols[i, k])) for i in range(n) for j in range(rows) for k in range(w) if vals[i, j, k] != 0.0}


def test_values_match_and_pattern_survives_a_small_shift() -> None:
    order, m_ctrl = 4, 60
    t = np.array([10.01, 10.5, 10.98, 20.03, 33.97, 40.4])  # in knot spacings
    start, frac = np.floor(t).astype(np.int64), np.mod(t, 1.0)
    win = StickyWindows(order, margin=0.05)
    v0 = _jac(start, order, 1)
    cols, vals = win.place(start, frac, v0, m_ctrl)
    assert cols.shape == (6, (order + 1) * 3)
    assert np.allclose(_dense(cols, vals, m_ctrl * 3), _dense(spline_columns(start, order), v0, m_ctrl * 3))
    pat0 = _pattern(cols, vals)
    # the rows near a knot (10.01, 10.98, 20.03, 33.97) cross it: same columns, same pattern
    t1 = t + np.array([-0.02, 0.01, 0.03, -0.04, 0.04, 0.01])
    start1, frac1 = np.floor(t1).astype(np.int64), np.mod(t1, 1.0)
    assert np.count_nonzero(start1 != start) == 4
    v1 = _jac(start1, order, 2)
    cols1, vals1 = win.place(start1, frac1, v1, m_ctrl)
    assert np.array_equal(cols1, cols)
    assert _pattern(cols1, vals1) == pat0
    assert np.allclose(_dense(cols1, vals1, m_ctrl * 3), _dense(spline_columns(start1, order), v1, m_ctrl * 3))
    # only the rows near a knot carry the structural neighbour: the others' pattern is the plain window
    n_plain = sum(1 for (i, _, _) in pat0 if i == 1)
    assert n_plain == 2 * order * 3


def test_a_row_moving_out_of_its_window_is_rebased() -> None:
    order, m_ctrl = 3, 40
    win = StickyWindows(order)
    start = np.array([5, 9])
    win.place(start, np.array([0.5, 0.5]), _jac(start, order, 3), m_ctrl)
    start2 = np.array([7, 9])  # two knots further: outside the window
    v = _jac(start2, order, 4)
    cols, vals = win.place(start2, np.array([0.5, 0.5]), v, m_ctrl)
    assert win.base[0] == 7
    assert np.allclose(_dense(cols, vals, m_ctrl * 3), _dense(spline_columns(start2, order), v, m_ctrl * 3))
