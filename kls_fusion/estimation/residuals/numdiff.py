"""The one numerical Jacobian of the project: central differences through retract/local.

Every analytic Jacobian in kls_fusion is checked against :func:`numerical_jacobian`.
On manifolds the input is perturbed with ``retract(x, dx)`` and the output difference is
taken with ``local(y0, y)`` (both default to plain vector addition/subtraction), so a
Jacobian w.r.t. a right perturbation ``R Exp(d)`` of a rotation is obtained with
``retract=so3_retract`` and an output rotation compared as ``Log(R0^T R)`` with
``local=so3_local`` -- the same conventions as GTSAM's ``retract``/``localCoordinates``.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from kls_fusion.geometry import so3


def euclidean_retract(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """x + dx with dx flattened to x's shape."""
    x = np.asarray(x, dtype=float)
    out: np.ndarray = x + np.asarray(dx, dtype=float).reshape(x.shape)
    return out


def euclidean_local(y0: Any, y: Any) -> np.ndarray:
    """(y - y0) flattened."""
    out: np.ndarray = (np.asarray(y, dtype=float) - np.asarray(y0, dtype=float)).reshape(-1)
    return out


def so3_retract(R: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Right perturbation R_j Exp(dx_j) of rotations R (..., 3, 3); dx flattened (..., 3)."""
    R = np.asarray(R, dtype=float)
    out: np.ndarray = R @ so3.exp(np.asarray(dx, dtype=float).reshape(R.shape[:-2] + (3,)))
    return out


def so3_local(R0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Log(R0_j^T R_j) flattened: the right-perturbation coordinates of R relative to R0."""
    R0 = np.asarray(R0, dtype=float)
    return so3.log(np.swapaxes(R0, -1, -2) @ np.asarray(R, dtype=float)).reshape(-1)


def numerical_jacobian(
    fun: Callable[[Any], Any],
    x: Any,
    *,
    retract: Callable[[Any, np.ndarray], Any] = euclidean_retract,
    local: Callable[[Any, Any], np.ndarray] = euclidean_local,
    dim: int | None = None,
    eps: float = 1e-6,
) -> np.ndarray:
    """Central-difference Jacobian d local(fun(x), fun(retract(x, dx))) / d dx at dx = 0.

    Args:
        fun: the function; its output is compared with ``local``.
        x: the point (an array, or anything ``retract`` understands).
        retract: ``retract(x, dx)`` with dx of shape (dim,); default x + dx.
        local: ``local(y0, y)`` giving a flat vector (p,); default (y - y0).ravel().
        dim: tangent dimension of x; default ``np.size(x)`` (3 per rotation for (m,3,3) arrays
            when ``retract`` is :func:`so3_retract`).
        eps: step in the tangent space.

    Returns:
        (p, dim) Jacobian.
    """
    if dim is None:
        arr = np.asarray(x)
        dim = arr.size // 3 if retract is so3_retract else arr.size
    y0 = fun(x)
    cols = []
    for k in range(dim):
        dx = np.zeros(dim)
        dx[k] = eps
        yp = local(y0, fun(retract(x, dx)))
        ym = local(y0, fun(retract(x, -dx)))
        cols.append((yp - ym) / (2.0 * eps))
    return np.stack(cols, axis=1)
