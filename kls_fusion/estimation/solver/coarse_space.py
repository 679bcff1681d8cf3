"""A coarse basis of the unknowns that holds the adjustment's softest directions.

With knots at the IMU rate, a trajectory control point carries the information of a few
accelerometer samples (diagonal ~1e14), while the slow, GNSS-held directions -- a common
translation, a drift the GNSS bias follows, a common time shift with the IMU delay -- carry
the information of the GNSS alone (~1e4-1e7 for the whole run).  Jacobi-scaled, those
directions have eigenvalues of 1e-13 to 1e-16: at the precision of double arithmetic, so a
Cholesky factor needs a ridge of ~1e-12 (numerically indefinite otherwise), and that ridge
is a fake prior of sigma ``1 / sqrt(ridge H_ii)`` on every unknown: summed over 1e5 control
points it pins exactly those directions (the trajectory's absolute position 10x too sure).

The coarse basis ``V`` (n, r) spans them explicitly: the position and rotation splines
resampled by a cubic B-spline on a coarse grid (``spacing_s``; rotations about the map
axes, i.e. tangent ``R_j^T e_k`` of control rotation j), every other free unknown (biases,
GNSS bias, calibration, planes) as its own column.  The Galerkin matrix ``E = V^T H V`` is
well conditioned (no IMU-rate stiffness), so :class:`~kls_fusion.estimation.solver.covariance.Posterior`
can treat span(V) exactly and the ridged factor only its H-orthogonal complement.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.sparse as sp

from kls_fusion.estimation.solver.problem import Problem
from kls_fusion.estimation.spline.bias_model import bias_grid
from kls_fusion.estimation.spline.bspline import basis_weights

COARSE_ORDER = 4  # cubic: C2, so a coarse mode has no acceleration jumps for the IMU to see


def coarse_space(prob: Problem, splines: Mapping[str, str], spacing_s: float) -> sp.csc_matrix:
    """(n_free, r) sparse coarse basis of ``prob``'s free unknowns.

    splines: blocks resampled on the coarse grid, name -> 'euclidean' (value (m, d), axes as
    they are) or 'so3' (rotations about the map axes); their time keys give the control
    times.  Every other free block contributes the identity.
    """
    order = prob.ordering()
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    r = 0
    for name, blk in prob.params.items():
        if blk.fixed:
            continue
        idx = order[name]
        kind = splines.get(name)
        if kind is None or blk.time_key is None:
            rows.append(idx)
            cols.append(r + np.arange(idx.shape[0]))
            vals.append(np.ones(idx.shape[0]))
            r += idx.shape[0]
            continue
        d = 3
        t = blk.time_key.reshape(-1, d)[:, 0]  # one time per control point
        grid = bias_grid(float(t.min()), float(t.max()), spacing_s)  # knots every ~spacing_s over the block
        seg, u = grid.locate(t)
        w = basis_weights(u, COARSE_ORDER)  # (m, 4)
        coarse = seg[:, None] + np.arange(COARSE_ORDER)[None, :]  # (m, 4) coarse control index
        m = t.shape[0]
        if kind == "so3":
            # tangent of control rotation j for a rotation about map axis k: R_j^T e_k (column k of R_j^T)
            dirs = np.swapaxes(blk.value, 1, 2)  # (m, 3 tangent, 3 map axes)
        else:
            dirs = np.broadcast_to(np.eye(d), (m, d, d))
        # entry (control j, tangent a) x (coarse c, axis k) = w[j, c] dirs[j, a, k]
        rr = np.broadcast_to(idx.reshape(m, 1, d, 1), (m, COARSE_ORDER, d, d))
        cc = np.broadcast_to(r + coarse[:, :, None, None] * d + np.arange(d)[None, None, None, :], (m, COARSE_ORDER, d, d))
        vv = w[:, :, None, None] * dirs[:, None, :, :]
        keep = vv != 0.0
        rows.append(rr[keep])
        cols.append(cc[keep])
        vals.append(vv[keep])
        r += grid.n_control(COARSE_ORDER) * d
    V = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(prob.n_free, r))
    return V[:, np.flatnonzero(np.diff(V.indptr))]  # a coarse function no control point reaches: dropped
