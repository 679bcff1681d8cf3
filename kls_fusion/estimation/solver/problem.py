"""A sparse least-squares problem: named parameter blocks + residual blocks -> J, r.

Parameter blocks hold the current values (Euclidean arrays or (m, 3, 3) rotations updated
by right perturbations ``R Exp(delta)``) and a *time key* per tangent coordinate; the
problem orders the free unknowns time-major (knots interleaved by time) with the global
parameters (time key +inf: scale factors, delay, lever arms, boresight) last, so the normal
matrix is block-banded plus a thin border.

A residual block is any object with ``name``, ``dim`` (residual components per measurement),
``loss`` (:class:`RobustLoss` or None) and ``linearize(params, jacobians) -> Linearization``.
It returns whitened residuals ``r`` (n, dim) and Jacobian blocks in the basalt style: for a
parameter block, the local tangent columns ``cols`` (n, w) each measurement touches and the
values ``vals`` (n, rows, w) for residual components ``row_offset .. row_offset+rows-1``.
The problem turns them into one COO/CSR matrix with numpy only (no per-measurement loop).
New residual types (plane constraints) and parameter blocks (planes, l_s, boresight) plug
in by being added with :meth:`Problem.add_parameter` / :meth:`Problem.add_residual`.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.spline.so3_spline import retract_rotations


@dataclass
class ParameterBlock:
    """One block of unknowns.

    value: (m, d) / (d,) for ``manifold='euclidean'`` or (m, 3, 3) for ``'so3'``;
    time_key: (tangent_size,) seconds used to order unknowns (None = global, ordered last);
    fixed: excluded from the solve (its Jacobian columns are dropped).
    """

    name: str
    value: np.ndarray
    manifold: str = "euclidean"
    time_key: np.ndarray | None = None
    fixed: bool = False

    def __post_init__(self) -> None:
        self.value = np.array(self.value, dtype=float)
        if self.manifold not in ("euclidean", "so3"):
            raise EstimationError(f"parameter '{self.name}': unknown manifold {self.manifold!r}")
        if self.manifold == "so3" and (self.value.ndim != 3 or self.value.shape[1:] != (3, 3)):
            raise EstimationError(f"parameter '{self.name}': so3 values must be (m, 3, 3), got {self.value.shape}")
        if self.time_key is not None:
            self.time_key = np.asarray(self.time_key, dtype=float).reshape(-1)
            if self.time_key.shape[0] != self.tangent_size:
                raise EstimationError(
                    f"parameter '{self.name}': time_key has {self.time_key.shape[0]} entries, "
                    f"tangent size is {self.tangent_size}"
                )

    @property
    def tangent_size(self) -> int:
        return self.value.shape[0] * 3 if self.manifold == "so3" else int(self.value.size)

    def retracted(self, dx: np.ndarray) -> np.ndarray:
        """Value moved by the tangent step dx (tangent_size,)."""
        if self.manifold == "so3":
            return retract_rotations(self.value, dx.reshape(-1, 3))
        out: np.ndarray = self.value + dx.reshape(self.value.shape)
        return out


@dataclass
class JacobianBlock:
    """d r / d (tangent of ``param``): cols (n, w) local tangent indices, vals (n, rows, w)."""

    param: str
    cols: np.ndarray
    vals: np.ndarray
    row_offset: int = 0


@dataclass
class Linearization:
    """Whitened residuals r (n, dim), Jacobian blocks (empty when not asked) and optional
    raw residuals (n, dim) in sensor units (for statistics)."""

    r: np.ndarray
    blocks: list[JacobianBlock] = field(default_factory=list)
    raw: np.ndarray | None = None


class ResidualBlock(Protocol):
    name: str
    dim: int
    loss: RobustLoss | None

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization: ...


@dataclass(frozen=True)
class RobustLoss:
    """Robust loss on the Mahalanobis norm e of a measurement's whitened residual.

    kind 'huber': rho = e^2/2 (e <= c), c (e - c/2) otherwise; 'cauchy': rho = c^2/2 log(1 + e^2/c^2).
    IRLS weight w(e) = rho'(e)/e multiplies the measurement's information.
    """

    kind: str = "huber"
    threshold: float = 3.0

    def __post_init__(self) -> None:
        if self.kind not in ("huber", "cauchy", "none") or not self.threshold > 0:
            raise EstimationError(f"robust loss {self.kind!r} with threshold {self.threshold} is not valid")

    def rho(self, e: np.ndarray) -> np.ndarray:
        c = self.threshold
        if self.kind == "huber":
            out: np.ndarray = np.where(e <= c, 0.5 * e * e, c * (e - 0.5 * c))
            return out
        if self.kind == "cauchy":
            return np.asarray(0.5 * c * c * np.log1p((e / c) ** 2))
        return np.asarray(0.5 * e * e)

    def weight(self, e: np.ndarray) -> np.ndarray:
        c = self.threshold
        if self.kind == "huber":
            return np.where(e <= c, 1.0, c / np.maximum(e, 1e-300))
        if self.kind == "cauchy":
            out: np.ndarray = 1.0 / (1.0 + (e / c) ** 2)
            return out
        return np.ones_like(e)


    def radial_factor(self, e: np.ndarray, floor: float) -> np.ndarray:
        """rho''(e) / w(e), clipped to [floor, 1]: the curvature of the loss along the residual direction
        relative to the IRLS weight (huber: 1 inside the threshold, 0 beyond; cauchy: (1 - u) / (1 + u),
        u = e^2 / c^2, negative beyond the threshold).  ``w (I - (1 - f) r^ r^T)`` is then the loss's
        Hessian with respect to the whitened residual with the negative radial curvature clipped."""
        c = self.threshold
        if self.kind == "huber":
            f = np.where(e <= c, 1.0, 0.0)
        elif self.kind == "cauchy":
            u = (e / c) ** 2
            f = (1.0 - u) / (1.0 + u)
        else:
            f = np.ones_like(e)
        out: np.ndarray = np.clip(f, floor, 1.0)
        return out


@dataclass
class RadialCurvature:
    """The second-order term of the robust losses at one evaluation, for the rows of
    :meth:`Problem.assemble`: per robust residual block the first row, the unit residual directions
    ``rhat`` (n, dim) and ``1 - f`` (n,) of :meth:`RobustLoss.radial_factor`.

    With the IRLS-weighted Jacobian J, ``J^T (u - (1 - f) rhat rhat^T u)`` with ``u = J v`` is the
    Newton (Triggs) Hessian of the robust cost times v (the gradient ``J^T r`` is unchanged): IRLS steps
    converge linearly as the weights follow the residuals, Newton steps quadratically."""

    parts: list[tuple[int, np.ndarray, np.ndarray]]

    def apply(self, u: np.ndarray) -> np.ndarray:
        """u - (1 - f) rhat rhat^T u per measurement (a copy of u, (N,))."""
        out = u.copy()
        for row0, rhat, g in self.parts:
            n, dim = rhat.shape
            seg = out[row0 : row0 + n * dim].reshape(n, dim)
            s = np.einsum("ij,ij->i", seg, rhat) * g
            seg -= rhat * s[:, None]
        return out


def make_loss(kind: str, threshold: float) -> RobustLoss | None:
    """RobustLoss from config values ('none' gives None)."""
    return None if kind == "none" else RobustLoss(kind, threshold)


@dataclass
class Evaluation:
    """All blocks at one point: total cost, per-block (name, Linearization, IRLS weights)."""

    cost: float
    parts: list[tuple[ResidualBlock, Linearization, np.ndarray]]


class Problem:
    """Parameter and residual blocks; builds the time-major ordered sparse system."""

    def __init__(self) -> None:
        self.params: dict[str, ParameterBlock] = {}
        self.residuals: list[ResidualBlock] = []
        self._order: dict[str, np.ndarray] | None = None
        self.n_free = 0

    # -- assembly
    def add_parameter(self, block: ParameterBlock) -> ParameterBlock:
        if block.name in self.params:
            raise EstimationError(f"parameter block '{block.name}' added twice")
        self.params[block.name] = block
        self._order = None
        return block

    def add_residual(self, block: ResidualBlock) -> None:
        self.residuals.append(block)

    def ordering(self) -> dict[str, np.ndarray]:
        """Global column (int64, -1 for fixed) of every tangent coordinate of every block."""
        if self._order is None:
            keys, owners = [], []
            for name, blk in self.params.items():
                if blk.fixed:
                    continue
                tk = blk.time_key if blk.time_key is not None else np.full(blk.tangent_size, np.inf)
                keys.append(tk)
                owners.append((name, blk.tangent_size))
            allkeys = np.concatenate(keys) if keys else np.zeros(0)
            perm = np.argsort(allkeys, kind="stable")
            col = np.empty_like(perm)
            col[perm] = np.arange(perm.shape[0])
            out: dict[str, np.ndarray] = {}
            pos = 0
            for name, size in owners:
                out[name] = col[pos : pos + size]
                pos += size
            for name, blk in self.params.items():
                if blk.fixed:
                    out[name] = np.full(blk.tangent_size, -1, dtype=np.int64)
            self._order = out
            self.n_free = int(perm.shape[0])
        return self._order

    def columns(self, name: str) -> np.ndarray:
        """Global columns of the free tangent coordinates of block ``name`` (-1 if fixed)."""
        return self.ordering()[name]

    # -- evaluation
    def evaluate(self, jacobians: bool = False, params: Mapping[str, ParameterBlock] | None = None) -> Evaluation:
        """Residuals (and Jacobians) of every block; cost = sum of (robust) 0.5 e^2."""
        params = self.params if params is None else params
        parts = []
        cost = 0.0
        for blk in self.residuals:
            lin = blk.linearize(params, jacobians)
            r = lin.r
            if not np.all(np.isfinite(r)):
                raise EstimationError(f"residual block '{blk.name}' produced non-finite residuals")
            if blk.loss is None:
                w = np.ones(r.shape[0])
                cost += 0.5 * float(np.sum(r * r))
            else:
                e = np.sqrt(np.sum(r * r, axis=1))
                w = blk.loss.weight(e)
                cost += float(np.sum(blk.loss.rho(e)))
            parts.append((blk, lin, w))
        return Evaluation(cost, parts)

    def assemble(self, ev: Evaluation, *, release: bool = False) -> tuple[sp.csr_matrix, np.ndarray]:
        """IRLS-weighted J (N, n_free) CSR and r (N,) from an evaluation with Jacobians.

        release: drop the evaluation's Jacobian blocks once copied (saves memory in LM).
        """
        order = self.ordering()
        rows_all, cols_all, vals_all, r_all = [], [], [], []
        row0 = 0
        for _blk, lin, w in ev.parts:
            n, dim = lin.r.shape
            sw = np.sqrt(w)
            r_all.append((lin.r * sw[:, None]).reshape(-1))
            for jb in lin.blocks:
                gcols = order[jb.param].astype(np.int32)
                c = gcols[jb.cols]  # (n, wdt)
                nrow = jb.vals.shape[1]
                rows = (row0 + np.arange(n, dtype=np.int64)[:, None] * dim + jb.row_offset
                        + np.arange(nrow)[None, :]).astype(np.int32)
                vals = jb.vals * sw[:, None, None]
                rr = np.broadcast_to(rows[:, :, None], vals.shape)
                cc = np.broadcast_to(c[:, None, :], vals.shape)
                keep = (cc >= 0) & (vals != 0.0)
                rows_all.append(rr[keep])
                cols_all.append(cc[keep])
                vals_all.append(vals[keep])
                del rr, cc, keep, vals
            if release:
                lin.blocks = []
            row0 += n * dim
        self.ordering()
        if rows_all:
            rows = np.concatenate(rows_all)
            cols = np.concatenate(cols_all)
            vals = np.concatenate(vals_all)
        else:
            rows = cols = np.zeros(0, np.int32)
            vals = np.zeros(0)
        del rows_all, cols_all, vals_all
        J = sp.csr_matrix((vals, (rows, cols)), shape=(row0, self.n_free))
        return J, np.concatenate(r_all) if r_all else np.zeros(0)

    def radial_curvature(self, ev: Evaluation, floor: float = 0.1) -> RadialCurvature | None:
        """The robust losses' radial curvature at ``ev`` for the rows of :meth:`assemble`
        (:class:`RadialCurvature`); None when no measurement is beyond the quadratic range."""
        parts = []
        row0 = 0
        for blk, lin, _w in ev.parts:
            n, dim = lin.r.shape
            if blk.loss is not None and n:
                e = np.sqrt(np.sum(lin.r * lin.r, axis=1))
                g = 1.0 - blk.loss.radial_factor(e, floor)
                sel = np.flatnonzero(g > 0.0)
                if sel.size:
                    rhat = np.zeros((n, dim))
                    rhat[sel] = lin.r[sel] / e[sel, None]
                    parts.append((row0, rhat, g))
            row0 += n * dim
        return RadialCurvature(parts) if parts else None

    def retract(self, dx: np.ndarray) -> dict[str, ParameterBlock]:
        """New parameter blocks moved by the global step dx (n_free,); self is unchanged."""
        order = self.ordering()
        out = {}
        for name, blk in self.params.items():
            if blk.fixed:
                out[name] = blk
                continue
            nb = ParameterBlock.__new__(ParameterBlock)
            nb.__dict__.update(blk.__dict__)
            nb.value = blk.retracted(dx[order[name]])
            out[name] = nb
        return out

    def set_params(self, params: Mapping[str, ParameterBlock]) -> None:
        for name, blk in params.items():
            self.params[name].value = blk.value

    # -- statistics
    def statistics(self, ev: Evaluation, n_params_by_block: Mapping[str, int] | None = None) -> dict[str, dict[str, Any]]:
        """Normalized residual statistics per block name (and per sub-group, see ``groups``)."""
        out: dict[str, dict[str, Any]] = {}
        for blk, lin, w in ev.parts:
            groups = getattr(blk, "groups", None) or {blk.name: slice(0, blk.dim)}
            for gname, sl in groups.items():
                r = lin.r[:, sl]
                n = r.shape[0]
                if n == 0:
                    continue
                ssq = float(np.sum(r * r))
                d = {
                    "n": int(n),
                    "mean": np.mean(r, axis=0).tolist(),
                    "rms": np.sqrt(np.mean(r * r, axis=0)).tolist(),
                    "chi2_per_dof": ssq / r.size,
                    "downweighted": int(np.count_nonzero(w < 0.999)) if blk.loss is not None else 0,
                }
                if lin.raw is not None:
                    raw = lin.raw[:, sl]
                    d["raw_rms"] = np.sqrt(np.mean(raw * raw, axis=0)).tolist()
                    d["raw_mean"] = np.mean(raw, axis=0).tolist()
                out[gname] = d
        return out


# ----------------------------------------------------------------- generic residual blocks


@dataclass
class PriorResidual:
    """Gaussian prior on Euclidean coordinates: r = (x[index] - mean) / sigma.

    index: (n,) flat indices into the block's value; mean, sigma: (n,).
    """

    name: str
    param: str
    index: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    loss: RobustLoss | None = None
    dim: int = 1

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        x = params[self.param].value.reshape(-1)[self.index]
        r = ((x - self.mean) / self.sigma)[:, None]
        blocks = []
        if jacobians:
            blocks.append(JacobianBlock(self.param, np.asarray(self.index)[:, None], (1.0 / self.sigma)[:, None, None]))
        return Linearization(r, blocks, raw=(x - self.mean)[:, None])


@dataclass
class DifferencePrior:
    """Random-walk prior between consecutive rows of an (m, d) Euclidean block:
    r_j = (x_{j+1} - x_j - 0) / sigma_j, sigma_j (m-1,) or scalar."""

    name: str
    param: str
    sigma: np.ndarray
    loss: RobustLoss | None = None
    dim: int = 3

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        x = params[self.param].value
        m, d = x.shape
        sig = np.broadcast_to(np.asarray(self.sigma, dtype=float), (m - 1,))
        diff = x[1:] - x[:-1]
        r = diff / sig[:, None]
        blocks = []
        if jacobians:
            j = np.arange(m - 1)
            cols = np.concatenate([(j[:, None] * d + np.arange(d)), ((j + 1)[:, None] * d + np.arange(d))], axis=1)
            vals = np.zeros((m - 1, d, 2 * d))
            eye = np.eye(d)
            vals[:, :, :d] = -eye / sig[:, None, None]
            vals[:, :, d:] = eye / sig[:, None, None]
            blocks.append(JacobianBlock(self.param, cols, vals))
        return Linearization(r, blocks, raw=diff)
