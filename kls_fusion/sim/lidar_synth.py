"""Small synthetic street scene and a rotating line scanner for the LiDAR tests (exact truth).

Scene (map ENU, street along x): road z=0 for y < 1.5, a 12 cm curb face at y=1.5, sidewalk
z=0.12 up to a facade at y=5, a 0.6 m x 0.6 m x 1.5 m pillar ("chimney") on the sidewalk, a
wall at y=-6, a noisy volume ("tree") and a see-through wire fence in front of the wall.
Rectangles carry their true plane (unit normal n, offset n.x).  The scanner: a vertical
line scanner (rays in the scanner x-z plane) on a head turning about the imu z axis on a
platform driving along x.  Not a physical simulator: just enough to know every point's truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.lidar.georeference import ScannerMount
from kls_fusion.types import FrameAngles, PoseSamples, Scan

T0_NS = 1_700_000_000_000_000_000  # absolute epoch: precision must survive it


@dataclass(frozen=True)
class Rect:
    """Rectangle: centre c, unit axes u, v (normal = u x v), half sizes hu, hv; name."""

    name: str
    c: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    hu: float
    hv: float

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)


def box(name: str, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> list[Rect]:
    """Four vertical sides and the top of an axis-aligned box."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    c = 0.5 * (lo_a + hi_a)
    h = 0.5 * (hi_a - lo_a)
    out = []
    for axis, sgn, tag in ((0, -1, "xm"), (0, 1, "xp"), (1, -1, "ym"), (1, 1, "yp")):
        cc = c.copy()
        cc[axis] += sgn * h[axis]
        other = 1 - axis
        u = np.zeros(3)
        u[other] = 1.0
        out.append(Rect(f"{name}_{tag}", tuple(cc), tuple(u), (0.0, 0.0, 1.0), h[other], h[2]))
    top = c.copy()
    top[2] = hi_a[2]
    out.append(Rect(f"{name}_top", tuple(top), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), h[0], h[1]))
    return out


def street_scene() -> list[Rect]:
    """The rectangles of the test street."""
    X = (1.0, 0.0, 0.0)
    Y = (0.0, 1.0, 0.0)
    Z = (0.0, 0.0, 1.0)
    return [
        Rect("road", (0.0, -2.25, 0.0), X, Y, 30.0, 3.75),
        Rect("curb", (0.0, 1.5, 0.06), X, Z, 30.0, 0.06),
        Rect("sidewalk", (0.0, 3.25, 0.12), X, Y, 30.0, 1.75),
        Rect("facade", (0.0, 5.0, 5.06), X, Z, 30.0, 4.94),
        Rect("wall", (0.0, -6.0, 2.0), X, Z, 30.0, 2.0),
        *box("chimney", (2.7, 3.0, 0.12), (3.3, 3.6, 1.62)),
    ]


TREE_CENTRE = np.array([-4.0, -3.5, 3.0])
TREE_RADIUS = 1.4
FENCE = Rect("fence", (6.0, -5.4, 0.75), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 3.0, 0.75)
FENCE_HIT_PROBABILITY = 0.25


@dataclass(frozen=True)
class Motion:
    """Analytic platform + head motion: imu pose in map.

    p(t) = [x0 + v t + 0.05 sin(1.3 t), y0 + 0.03 sin(0.7 t), z0 + 0.02 sin(2.1 t)];
    R(t) = Rz(yaw0 + w t + 0.5 a t^2) Rx(0.01 sin(1.7 t)) Ry(0.015 sin(1.1 t)) (head angle in yaw),
    with t in s from the epoch.
    """

    x0: float = -1.0
    y0: float = 0.0
    z0: float = 2.0
    v: float = 1.0
    w: float = 2.6
    a: float = 0.0
    yaw0: float = 0.3

    def head_angle(self, t: np.ndarray) -> np.ndarray:
        return self.yaw0 + self.w * t + 0.5 * self.a * t * t

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        p = np.stack(
            [
                self.x0 + self.v * t + 0.05 * np.sin(1.3 * t),
                self.y0 + 0.03 * np.sin(0.7 * t),
                self.z0 + 0.02 * np.sin(2.1 * t),
            ],
            axis=-1,
        )
        half = 0.5 * np.stack([self.head_angle(t), 0.01 * np.sin(1.7 * t), 0.015 * np.sin(1.1 * t)], -1)
        c, s = np.cos(half), np.sin(half)
        z = np.zeros_like(t)
        qz = np.stack([z, z, s[..., 0], c[..., 0]], -1)
        qx = np.stack([s[..., 1], z, z, c[..., 1]], -1)
        qy = np.stack([z, s[..., 2], z, c[..., 2]], -1)
        return so3.quat_to_matrix(so3.quat_multiply(so3.quat_multiply(qz, qx), qy)), p

    def samples(self, t0_s: float, t1_s: float, rate_hz: float) -> PoseSamples:
        n = int(round((t1_s - t0_s) * rate_hz)) + 1
        t_ns = T0_NS + np.round((t0_s + np.arange(n) / rate_hz) * 1e9).astype(np.int64)
        R, p = self.pose((t_ns - T0_NS) * 1e-9)
        return PoseSamples(t_ns=t_ns, p=p, q=so3.matrix_to_quat(R))

    def frame_angles(self, t0_s: float, t1_s: float, rate_hz: float = 100.0) -> FrameAngles:
        n = int(round((t1_s - t0_s) * rate_hz)) + 1
        t_ns = T0_NS + np.round((t0_s + np.arange(n) / rate_hz) * 1e9).astype(np.int64)
        ang = np.angle(np.exp(1j * self.head_angle((t_ns - T0_NS) * 1e-9)))  # wrapped like an encoder
        return FrameAngles(t_ns=t_ns, angle=ang)


MOUNT = ScannerMount(so3.exp(np.array([0.004, -0.003, 0.01])), np.array([0.02, -0.01, 0.12]))


def _hit_rects(o: np.ndarray, d: np.ndarray, rects: list[Rect]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest positive ray parameter (n,) and rect index (n,) (inf / -1 for no hit)."""
    ox, oy, oz = (np.ascontiguousarray(o[:, k]) for k in range(3))
    dx, dy, dz = (np.ascontiguousarray(d[:, k]) for k in range(3))
    best = np.full(o.shape[0], np.inf)
    which = np.full(o.shape[0], -1)
    for k, r in enumerate(rects):
        n = r.normal
        c = np.asarray(r.c)
        u, v = np.asarray(r.u), np.asarray(r.v)
        dn = dx * n[0] + dy * n[1] + dz * n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c[0] - ox) * n[0] + (c[1] - oy) * n[1] + (c[2] - oz) * n[2]) / dn
        hx, hy, hz = ox + t * dx - c[0], oy + t * dy - c[1], oz + t * dz - c[2]
        ok = (t > 0.3) & (t < best)
        ok &= np.abs(hx * u[0] + hy * u[1] + hz * u[2]) <= r.hu
        ok &= np.abs(hx * v[0] + hy * v[1] + hz * v[2]) <= r.hv
        best = np.where(ok, t, best)
        which = np.where(ok, k, which)
    return best, which


def scan(
    motion: Motion,
    t0_s: float,
    t1_s: float,
    *,
    line_rate: float = 150.0,
    points_per_line: int = 2000,
    range_noise: float = 0.003,
    mount: ScannerMount = MOUNT,
    seed: int = 0,
    with_tree: bool = True,
    with_fence: bool = True,
) -> tuple[Scan, np.ndarray, list[str]]:
    """Simulated points between t0_s and t1_s.

    Returns (scan, hit, names): the Scan (scanner frame, absolute int64 ns), per point the
    index into ``names`` of the object it hit (rect names, then "tree", "fence").
    """
    rng = np.random.default_rng(seed)
    rects = street_scene()
    names = [r.name for r in rects] + ["tree", "fence"]
    n_lines = int(np.floor((t1_s - t0_s) * line_rate))
    j = np.arange(n_lines * points_per_line)
    line = j // points_per_line
    k = j % points_per_line
    t = t0_s + line / line_rate + k / (line_rate * points_per_line)
    alpha = -np.pi + 2.0 * np.pi * (k + 0.5) / points_per_line
    blocked = np.abs(alpha + 0.5 * np.pi) < 0.6  # straight down: the platform
    blocked |= np.sin(alpha) > 0.88  # steeper than 62 deg up: nothing to hit in this scene
    t, alpha = t[~blocked], alpha[~blocked]
    t_ns = T0_NS + np.round(t * 1e9).astype(np.int64)
    ts = (t_ns - T0_NS) * 1e-9
    d_s = np.stack([np.cos(alpha), np.zeros_like(alpha), np.sin(alpha)], axis=1)
    R, p = motion.pose(ts)
    o = np.einsum("nij,j->ni", R, mount.l_imu_scanner) + p
    d = np.einsum("nij,nj->ni", R, d_s @ mount.M_imu_scanner.T)
    rng_hit, which = _hit_rects(o, d, rects)
    if with_fence:
        tf, wf = _hit_rects(o, d, [FENCE])
        wire = (wf >= 0) & (tf < rng_hit) & (rng.random(t.shape[0]) < FENCE_HIT_PROBABILITY)
        rng_hit = np.where(wire, tf + rng.normal(0.0, 0.01, t.shape[0]), rng_hit)
        which = np.where(wire, len(rects) + 1, which)
    if with_tree:
        oc = o - TREE_CENTRE
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - TREE_RADIUS**2)
        sq = np.sqrt(np.maximum(disc, 0.0))
        t_in, t_out = -b - sq, -b + sq
        depth = rng.exponential(0.5, t.shape[0])
        leaf = (disc > 0) & (t_in > 0.3) & (t_in + depth < t_out) & (t_in < rng_hit)
        rng_hit = np.where(leaf, t_in + depth, rng_hit)
        which = np.where(leaf, len(rects), which)
    hit = np.isfinite(rng_hit) & (which >= 0) & (rng_hit < 60.0)
    r = rng_hit[hit] + rng.normal(0.0, range_noise, int(hit.sum()))
    xyz = d_s[hit] * r[:, None]
    sc = Scan(t_ns=t_ns[hit], xyz=xyz, intensity=np.ones(int(hit.sum()), np.float32), stamp_ns=int(t_ns[0]))
    return sc, which[hit], names


# --------------------------------------------------------------------------- cached datasets


class TwoPasses:
    """Pass A (segments 0, 1) drives +x along y=0 from t=0; pass B (segment 2) drives -x
    along y=-1 from t=10 s, head turning the other way.  ``pose`` covers both."""

    A = Motion()
    B = Motion(x0=2.0, y0=-1.0, v=-1.0, yaw0=1.0, w=-2.6)
    OFFSET_B_S = 10.0

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        RA, pA = self.A.pose(t)
        RB, pB = self.B.pose(t - self.OFFSET_B_S)
        a = t < 5.0
        return np.where(a[..., None, None], RA, RB), np.where(a[..., None], pA, pB)

    def samples(self, rate_hz: float = 1000.0) -> PoseSamples:
        parts = []
        for t0, t1 in ((-0.5, 3.0), (9.5, 13.0)):
            n = int(round((t1 - t0) * rate_hz)) + 1
            t_ns = T0_NS + np.round((t0 + np.arange(n) / rate_hz) * 1e9).astype(np.int64)
            R, p = self.pose((t_ns - T0_NS) * 1e-9)
            parts.append(PoseSamples(t_ns=t_ns, p=p, q=so3.matrix_to_quat(R)))
        return PoseSamples.concat(parts)

    def segments(self) -> list[tuple[Motion, float, float, float]]:
        """(motion, t0, t1, time offset) per segment: two half rotations per pass."""
        return [(self.A, 0.0, 1.2, 0.0), (self.A, 1.2, 2.4, 0.0), (self.B, 0.0, 1.2, 10.0)]


_CACHE: dict[str, object] = {}


def one_segment():  # type: ignore[no-untyped-def]
    """(scan, hit, names, PoseInterpolator truth at 1 kHz, features, map_planes) of one half rotation, cached."""
    if "one" not in _CACHE:
        from kls_fusion.config import Config
        from kls_fusion.geometry.pose_interpolation import PoseInterpolator
        from kls_fusion.lidar.features import extract_features

        motion = Motion()
        sc, hit, names = scan(motion, 0.0, 1.2, seed=11)
        traj = PoseInterpolator(motion.samples(-0.5, 2.0, 1000.0))
        feats, planes = extract_features(sc, traj, MOUNT, Config().lidar, segment=0)
        _CACHE["one"] = (sc, hit, names, traj, feats, planes)
    return _CACHE["one"]


def majority(hit: np.ndarray, labels: np.ndarray, n_planes: int, n_names: int) -> tuple[np.ndarray, np.ndarray]:
    """Per detected plane: the object most of its points hit, and that object's share."""
    sel = labels >= 0
    counts = np.zeros((n_planes, n_names), np.int64)
    np.add.at(counts, (labels[sel], hit[sel]), 1)
    return counts.argmax(axis=1), counts.max(axis=1) / np.maximum(counts.sum(axis=1), 1)


def two_passes():  # type: ignore[no-untyped-def]
    """(TwoPasses, truth PoseSamples, features of 3 segments, majority object per feature, names), cached."""
    if "two" not in _CACHE:
        from kls_fusion.config import Config
        from kls_fusion.geometry.pose_interpolation import PoseInterpolator
        from kls_fusion.lidar.features import PlaneFeatures, extract_features

        tp = TwoPasses()
        grid = tp.samples()
        traj = PoseInterpolator(grid)
        feats, majs = [], []
        names: list[str] = []
        for k, (motion, t0, t1, off) in enumerate(tp.segments()):
            sc, hit, names = scan(motion, t0, t1, seed=20 + k)
            sc = Scan(t_ns=sc.t_ns + int(round(off * 1e9)), xyz=sc.xyz, intensity=sc.intensity, stamp_ns=sc.stamp_ns)
            f, planes = extract_features(sc, traj, MOUNT, Config().lidar, segment=k)
            maj, _ = majority(hit, planes.labels, len(f), len(names))
            feats.append(f)
            majs.append(maj)
        _CACHE["two"] = (tp, grid, PlaneFeatures.concat(feats), np.concatenate(majs), names)
    return _CACHE["two"]
