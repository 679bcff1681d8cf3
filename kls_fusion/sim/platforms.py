"""Carrier platforms: smooth base trajectories of a car, a cargo bike, a walker and a plain
automotive GNSS/IMU vehicle (no rotating head, no scanner).

A base trajectory is the motion of the non-rotating base of the scanner.  It is built as:

1. a route (street centre-line polyline offset to the driving lane, or the sidewalk ring),
   Gaussian-smoothed along its length (round corners, continuous curvature) and
   interpolated by a cubic spline in arc length;
2. a speed profile: cruise speeds varying slowly along the route, limited by lateral
   acceleration in curves, by the acceleration / braking limits (forward and backward
   passes), with a static start, stops (traffic) and a static end; smoothed in time;
3. samples at 25 Hz (``sample_rate_hz``) of the reference point ``p_ref`` (x, y on the path plus sway, z on the
   surface plus bounce) and of the ZYX Euler angles (heading along the path; pitch and roll
   from the terrain, from the dynamics - dive under braking, body roll or lean in curves -
   and band-limited vibration (< 5 Hz) or the gait of a walker; potholes: raised-cosine dips
   of 0.15-0.3 s under the front, then the rear wheels, vertical acceleration ~10 m/s^2);
4. one quintic interpolating B-spline (``scipy.interpolate.make_interp_spline``, k = 5,
   C4) through those samples: the spline *is* the truth, with exact analytic first and
   second derivatives.

The base frame's origin (``base_link``) sits on the head's rotation axis at
``p_base = p_ref + R_map_base l_ref_axis``.  Time is float64 seconds from the start of the
run (t = 0); the spline is valid on [-2 s, t_end + 2 s].
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BSpline, CubicSpline, make_interp_spline
from scipy.ndimage import gaussian_filter1d
from scipy.signal import butter, sosfiltfilt

from kls_fusion.errors import ConfigError
from kls_fusion.sim.scene import SceneLayout

SAMPLE_RATE_HZ = 25.0  # spline sample rate of the base signals
FINE_RATE_HZ = 100.0  # speed-profile integration grid
PAD_S = 2.0  # the spline covers [-PAD_S, t_end + PAD_S]
G = 9.81


@dataclass(frozen=True)
class PlatformSpec:
    """Parameters of a carrier platform (SI units; angles in rad unless ``_deg``)."""

    name: str
    route: str  # "figure8" (car, bike: A ccw, B ccw, A cw, B cw) | "sidewalk" (ring around block A)
    lane_offset: float  # m to the right of the street centre line
    corner_sigma: float  # m, Gaussian smoothing of the route (rounds corners)
    cruise_speed: tuple[float, float]  # m/s, range of the slowly varying cruise speed
    cruise_length: float  # m, correlation length of the cruise-speed variation
    lat_accel_max: float  # m/s^2 in curves
    accel_max: float  # m/s^2
    brake_max: float  # m/s^2
    static_start_s: float
    static_end_s: float
    stops: int  # intermediate stops (traffic, pauses)
    stop_s: tuple[float, float]  # stop duration range, s
    ref_height: float  # m, height of p_ref above the surface (roll centre / hip)
    l_ref_axis: tuple[float, float, float]  # m, base origin (on the rotation axis) from p_ref, base axes
    follows_terrain: bool  # pitch/roll follow the surface slope (wheeled)
    pitch_per_accel: float  # rad per m/s^2 of longitudinal acceleration (dive: +pitch when braking)
    roll_per_lat_accel: float  # rad per m/s^2 of lateral acceleration (body roll outwards)
    lean: bool  # leans into curves like a bicycle (roll = -atan(a_lat / g))
    vib_z: float  # m RMS, band-limited vertical vibration
    vib_roll_deg: float  # RMS
    vib_pitch_deg: float
    vib_yaw_deg: float
    vib_cutoff_hz: float  # <= 5 Hz
    bounce_hz: float = 0.0  # body bounce / gait / pedalling fundamental (0 = none)
    bounce_z: float = 0.0  # m amplitude at bounce_hz
    sway_lateral: float = 0.0  # m amplitude at bounce_hz / 2 (walker sway)
    sway_roll_deg: float = 0.0  # amplitude at bounce_hz / 2
    sway_yaw_deg: float = 0.0  # amplitude at bounce_hz / 2
    bounce_pitch_deg: float = 0.0  # amplitude at bounce_hz
    surge: float = 0.0  # m amplitude of along-track oscillation at bounce_hz
    laps: int = 1  # the route driven this many times (figure8)
    sample_rate_hz: float = SAMPLE_RATE_HZ  # spline samples of the base signals
    potholes_per_km: float = 0.0  # potholes along the route (Poisson)
    pothole_accel: tuple[float, float] = (4.0, 10.0)  # m/s^2, peak vertical acceleration at p_ref (the IMU ahead of it: ~1.5x)
    pothole_length_s: tuple[float, float] = (0.15, 0.3)  # duration of one wheel's dip
    wheelbase: float = 2.7  # m, front to rear wheel (the rear wheels hit the pothole wheelbase / v later)
    track: float = 1.6  # m, left to right wheel (a pothole under one side rolls the body)
    rotating_head: bool = True  # a rotating scanner head (encoder topic) on the base
    lidar: bool = True  # a laser scanner (points topic)
    default_duration_s: float | None = None  # s, the run's default length (None: the whole route)
    imu_rate_hz: float = 400.0
    gnss_rate_hz: float = 7.0
    stop_at_s: tuple[float, ...] = ()  # s of driving (static start included, holds excluded): scheduled stops instead of random ones


PLATFORMS: dict[str, PlatformSpec] = {
    "car": PlatformSpec(
        name="car", route="figure8", lane_offset=1.6, corner_sigma=3.0, cruise_speed=(5.0, 9.5),
        cruise_length=120.0, lat_accel_max=2.0, accel_max=1.3, brake_max=1.8, static_start_s=5.0,
        static_end_s=3.0, stops=3, stop_s=(6.0, 14.0), ref_height=0.45, l_ref_axis=(-0.6, 0.0, 1.75),
        follows_terrain=True, pitch_per_accel=0.006, roll_per_lat_accel=0.009, lean=False,
        vib_z=0.0025, vib_roll_deg=0.12, vib_pitch_deg=0.15, vib_yaw_deg=0.04, vib_cutoff_hz=3.0,
        bounce_hz=1.3, bounce_z=0.003, bounce_pitch_deg=0.08,
    ),
    "bike": PlatformSpec(
        name="bike", route="figure8", lane_offset=2.3, corner_sigma=2.5, cruise_speed=(4.0, 5.5),
        cruise_length=90.0, lat_accel_max=1.8, accel_max=0.8, brake_max=1.5, static_start_s=5.0,
        static_end_s=3.0, stops=2, stop_s=(3.0, 6.0), ref_height=0.0, l_ref_axis=(0.35, 0.0, 1.55),
        follows_terrain=True, pitch_per_accel=0.004, roll_per_lat_accel=0.0, lean=True,
        vib_z=0.003, vib_roll_deg=0.15, vib_pitch_deg=0.15, vib_yaw_deg=0.1, vib_cutoff_hz=3.5,
        bounce_hz=1.15, bounce_z=0.002, sway_roll_deg=1.2, sway_yaw_deg=0.5, bounce_pitch_deg=0.1,
    ),
    "foot": PlatformSpec(
        name="foot", route="sidewalk", lane_offset=0.0, corner_sigma=0.9, cruise_speed=(1.4, 1.6),
        cruise_length=40.0, lat_accel_max=0.6, accel_max=0.5, brake_max=0.6, static_start_s=5.0,
        static_end_s=3.0, stops=1, stop_s=(4.0, 8.0), ref_height=1.0, l_ref_axis=(-0.25, 0.0, 0.95),
        follows_terrain=False, pitch_per_accel=0.02, roll_per_lat_accel=-0.02, lean=False,
        vib_z=0.001, vib_roll_deg=0.2, vib_pitch_deg=0.2, vib_yaw_deg=0.3, vib_cutoff_hz=3.0,
        bounce_hz=1.9, bounce_z=0.018, sway_lateral=0.02, sway_roll_deg=1.5, sway_yaw_deg=2.0,
        bounce_pitch_deg=1.0, surge=0.012,
    ),
    # a plain GNSS/IMU car: the IMU 1.2 m ahead of the rear axle (the no-slip point), urban speeds,
    # traffic stops, potholes; 100 Hz IMU, 1 Hz GNSS; 8 minutes of three laps of the figure eight
    "automotive": PlatformSpec(
        name="automotive", route="figure8", lane_offset=1.6, corner_sigma=4.0, cruise_speed=(8.0, 13.0),
        cruise_length=200.0, lat_accel_max=2.5, accel_max=1.8, brake_max=2.5, static_start_s=5.0,
        static_end_s=3.0, stops=4, stop_s=(5.0, 20.0), ref_height=0.35, l_ref_axis=(1.2, 0.0, 0.3),
        follows_terrain=True, pitch_per_accel=0.005, roll_per_lat_accel=0.008, lean=False,
        vib_z=0.002, vib_roll_deg=0.08, vib_pitch_deg=0.1, vib_yaw_deg=0.03, vib_cutoff_hz=4.0,
        bounce_hz=1.2, bounce_z=0.003, bounce_pitch_deg=0.06, laps=3, sample_rate_hz=50.0,
        potholes_per_km=3.0, rotating_head=False, lidar=False, default_duration_s=480.0,
        imu_rate_hz=100.0, gnss_rate_hz=1.0,
    ),
}


def platform_spec(name: str) -> PlatformSpec:
    """The :class:`PlatformSpec` of ``name`` (car, bike, foot, automotive)."""
    try:
        return PLATFORMS[name]
    except KeyError:
        raise ConfigError(f"unknown platform {name!r} (choose from {', '.join(PLATFORMS)})") from None


# ----------------------------------------------------------------------------------- routes


def route_waypoints(spec: PlatformSpec, layout: SceneLayout) -> np.ndarray:
    """(k, 2) route polyline in map xy (street centre lines, before the lane offset)."""
    xw, xm, xe = layout.ns_streets_x
    ys, yn = layout.ew_streets_y
    if spec.route == "figure8":
        # block A (west) counter-clockwise, block B (east) counter-clockwise, A clockwise, B clockwise
        lap = np.array([
            (xm, ys + 20), (xm, yn), (xw, yn), (xw, ys), (xm, ys), (xe, ys), (xe, yn), (xm, yn), (xm, ys),
            (xw, ys), (xw, yn), (xm, yn), (xe, yn), (xe, ys), (xm, ys), (xm, yn - 26),
        ], dtype=float)
        # a lap ends northbound on the middle street, the next one continues north from there
        return np.vstack([lap] + [lap[1:]] * (max(int(spec.laps), 1) - 1))
    if spec.route == "sidewalk":
        block = min((b for b in layout.blocks if b.name.startswith("inner")), key=lambda b: b.x0)
        c = layout.sidewalk_width / 2
        x0, x1, y0, y1 = block.x0 + c, block.x1 - c, block.y0 + c, block.y1 - c
        # counter-clockwise around the block, starting on its east side
        return np.array([(x1, y0 + 25), (x1, y1), (x0, y1), (x0, y0), (x1, y0), (x1, y0 + 23)], dtype=float)
    raise ConfigError(f"platform {spec.name}: unknown route {spec.route!r}")


def _offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted ``offset`` m to the right of the travel direction (corners by line intersection)."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    out = [pts[0] + offset * right[0]]
    for i in range(1, len(pts) - 1):
        a0, da = pts[i] + offset * right[i - 1], d[i - 1]
        b0, db = pts[i] + offset * right[i], d[i]
        cross = da[0] * db[1] - da[1] * db[0]
        if abs(cross) < 1e-9:  # straight on
            out.append(a0)
            continue
        s = ((b0 - a0)[0] * db[1] - (b0 - a0)[1] * db[0]) / cross
        out.append(a0 + s * da)
    out.append(pts[-1] + offset * right[-1])
    return np.array(out)


@dataclass(frozen=True, eq=False)
class SmoothPath:
    """Smooth planar path: cubic splines x(s), y(s) in (approximately) arc length s (m)."""

    spline: CubicSpline  # s -> (x, y)
    length: float

    def xy(self, s: np.ndarray) -> np.ndarray:
        return self.spline(np.clip(s, 0.0, self.length))

    def heading(self, s: np.ndarray) -> np.ndarray:
        d = self.spline(np.clip(s, 0.0, self.length), 1)
        return np.arctan2(d[..., 1], d[..., 0])

    def curvature(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length)
        d1, d2 = self.spline(s, 1), self.spline(s, 2)
        num = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        return num / np.maximum(np.sum(d1 * d1, axis=-1), 1e-12) ** 1.5


def smooth_path(waypoints: np.ndarray, sigma: float, step: float = 0.1) -> SmoothPath:
    """Round the polyline's corners: dense resampling, Gaussian smoothing (sigma m), cubic spline."""
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s_nodes = np.concatenate([[0.0], np.cumsum(seg)])
    # extend both ends straight so that the smoothing does not pull them in
    ext = 6.0 * sigma
    d0 = (waypoints[1] - waypoints[0]) / seg[0]
    d1 = (waypoints[-1] - waypoints[-2]) / seg[-1]
    pts = np.vstack([waypoints[0] - ext * d0, waypoints, waypoints[-1] + ext * d1])
    s_nodes = np.concatenate([[-ext], s_nodes, [s_nodes[-1] + ext]])
    s_dense = np.arange(s_nodes[0], s_nodes[-1] + 1e-9, step)
    dense = np.stack([np.interp(s_dense, s_nodes, pts[:, 0]), np.interp(s_dense, s_nodes, pts[:, 1])], axis=1)
    sm = gaussian_filter1d(dense, sigma / step, axis=0, mode="nearest")
    keep = (s_dense >= 0.0) & (s_dense <= s_nodes[-2])
    sm = sm[keep]
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(sm, axis=0), axis=1))])
    return SmoothPath(CubicSpline(chord, sm, axis=0), float(chord[-1]))


# ----------------------------------------------------------------------------------- speed


def _smooth_noise(rng: np.random.Generator, n: int, corr: float) -> np.ndarray:
    """Unit-variance Gaussian noise with a Gaussian correlation of ``corr`` samples."""
    x = gaussian_filter1d(rng.normal(size=n + int(8 * corr)), corr, mode="wrap")[int(4 * corr):][:n]
    return x / max(float(np.std(x)), 1e-12)


def _limited_speed(spec: PlatformSpec, s: np.ndarray, v_t: np.ndarray) -> np.ndarray:
    """Speed (m/s) at arc lengths s under the targets v_t and the braking / acceleration limits."""
    # v^2 <= v_t[j]^2 + 2 b (s_j - s_i) for all j > i (braking) and <= v_t[j]^2 + 2 a (s_i - s_j), j < i
    w_b = v_t**2 + 2.0 * spec.brake_max * s
    v2 = np.minimum.accumulate(w_b[::-1])[::-1] - 2.0 * spec.brake_max * s
    w_a = np.minimum(v2, v_t**2) - 2.0 * spec.accel_max * s
    v2 = np.minimum(v2, np.minimum.accumulate(w_a) + 2.0 * spec.accel_max * s)
    out: np.ndarray = np.sqrt(np.maximum(v2, 0.0))
    return out


def speed_profile(spec: PlatformSpec, path: SmoothPath, rng: np.random.Generator, ds: float = 0.25
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(t_fine (m,), s_fine (m,)): arc length over time on the 100 Hz grid, t from 0.

    Starts with ``static_start_s`` at rest, ends with ``static_end_s`` at rest.  Stops in between:
    at the driving times ``stop_at_s`` when given (scheduled), else ``stops`` on random straight
    stretches; each holds for a duration drawn from ``stop_s``.
    """
    s = np.arange(0.0, path.length, ds)
    s = np.append(s, path.length)
    lo, hi = spec.cruise_speed
    cruise = lo + (hi - lo) * 0.5 * (1.0 + np.tanh(_smooth_noise(rng, s.size, spec.cruise_length / ds)))
    kappa = np.abs(path.curvature(s))
    v_t = np.minimum(cruise, np.sqrt(spec.lat_accel_max / np.maximum(kappa, 1e-9)))
    v_t[0] = v_t[-1] = 0.0
    # stops on straight stretches
    stop_idx: list[int] = []
    straight = np.flatnonzero((kappa < 0.005) & (s > 0.1 * path.length) & (s < 0.9 * path.length))
    if spec.stop_at_s:
        # scheduled stops: at the arc lengths reached after stop_at_s of driving without stops
        v0 = _limited_speed(spec, s, v_t)
        t0 = np.concatenate([[0.0], np.cumsum(2.0 * ds / np.maximum(v0[:-1] + v0[1:], 1e-6))]) + spec.static_start_s
        stop_idx = sorted({int(i) for i in np.clip(np.searchsorted(t0, spec.stop_at_s), 1, s.size - 2)})
        v_t[stop_idx] = 0.0
    elif spec.stops and straight.size:
        picks = np.sort(rng.choice(straight, size=min(spec.stops, straight.size), replace=False))
        for i in picks:
            if all(abs(s[i] - s[j]) > 60.0 for j in stop_idx):
                stop_idx.append(int(i))
        v_t[stop_idx] = 0.0
    v = _limited_speed(spec, s, v_t)
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-6)
    t = np.concatenate([[0.0], np.cumsum(dt)]) + spec.static_start_s
    holds = np.array([rng.uniform(*spec.stop_s) for _ in stop_idx])
    for i, hold in zip(stop_idx, holds):
        t[i + 1:] += hold
    # at rest during each hold: (t_i, s_i) -> (t_i + hold, s_i)
    order = np.argsort(stop_idx)
    ins = np.asarray(stop_idx, dtype=int)[order]
    t = np.insert(t, ins + 1, t[ins] + holds[order] if ins.size else [])
    s = np.insert(s, ins + 1, s[ins])
    t_total = t[-1] + spec.static_end_s
    t_fine = np.arange(-PAD_S, t_total + PAD_S + 1e-9, 1.0 / FINE_RATE_HZ)
    s_fine = np.interp(t_fine, t, s, left=0.0, right=path.length)
    s_fine = gaussian_filter1d(s_fine, 0.35 * FINE_RATE_HZ, mode="nearest")
    return t_fine, np.clip(s_fine, 0.0, path.length)


# ----------------------------------------------------------------------------------- vibration


def _band_noise(rng: np.random.Generator, n: int, rms: float, cutoff_hz: float, fs: float) -> np.ndarray:
    """Band-limited Gaussian noise (4th-order Butterworth low-pass, zero phase), given RMS."""
    if rms <= 0.0:
        return np.zeros(n)
    sos = butter(4, min(cutoff_hz, 0.45 * fs), fs=fs, output="sos")
    x = sosfiltfilt(sos, rng.normal(size=n + 200))[100:-100]
    return rms * x / max(float(np.std(x)), 1e-12)


def _phase(rng: np.random.Generator, t: np.ndarray, f0: float, fs: float) -> np.ndarray:
    """Phase (rad) of an oscillation at ~f0 Hz whose frequency wanders by ~4 % (gait, pedalling)."""
    f = f0 * (1.0 + 0.04 * _smooth_noise(rng, t.size, 10.0 * fs))
    return 2.0 * np.pi * np.cumsum(f) / fs + rng.uniform(0, 2 * np.pi)


# ----------------------------------------------------------------------------------- trajectory


@dataclass(frozen=True, eq=False)
class BaseTrajectory:
    """Base (non-rotating) motion: quintic B-spline of [x, y, z, roll, pitch, yaw] over time.

    ``p_ref`` (x, y, z) map ENU m and ZYX Euler angles rad (R_map_base = Rz(yaw) Ry(pitch)
    Rx(roll)); t float64 s from the start of the run; valid on [-2, t_end + 2].
    """

    spline: BSpline
    t_end: float
    platform: str
    l_ref_axis: np.ndarray  # (3,) base origin from p_ref in base axes, m
    route_length: float
    path: SmoothPath
    stop_times: tuple[float, ...] = ()
    potholes: tuple[tuple[float, ...], ...] = ()  # (front-wheel time s, peak accel m/s^2, duration s, side)
    _d1: BSpline = field(init=False, repr=False)
    _d2: BSpline = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_d1", self.spline.derivative(1))
        object.__setattr__(self, "_d2", self.spline.derivative(2))

    def evaluate(self, t: np.ndarray, order: int = 2) -> tuple[np.ndarray, ...]:
        """Values (n, 6) and derivatives up to ``order`` (d/dt, d2/dt2) at times t (n,) s."""
        t = np.asarray(t, dtype=float)
        out = [self.spline(t)]
        if order >= 1:
            out.append(self._d1(t))
        if order >= 2:
            out.append(self._d2(t))
        return tuple(out)


def build_base_trajectory(spec: PlatformSpec, layout: SceneLayout, seed: int) -> BaseTrajectory:
    """The base trajectory of ``spec`` through ``layout`` (deterministic from ``seed``)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBA5E, sum(map(ord, spec.name))]))
    way = _offset_polyline(route_waypoints(spec, layout), spec.lane_offset)
    path = smooth_path(way, spec.corner_sigma)
    t_fine, s_fine = speed_profile(spec, path, rng)
    step = int(round(FINE_RATE_HZ / spec.sample_rate_hz))
    fs = FINE_RATE_HZ / step
    t = t_fine[::step]
    s = s_fine[::step]
    n = t.size
    v = np.gradient(s_fine, t_fine)[::step]
    a_long = np.gradient(gaussian_filter1d(np.gradient(s_fine, t_fine), 0.1 * FINE_RATE_HZ), t_fine)[::step]
    kappa = path.curvature(s)
    a_lat = v * v * kappa  # > 0 in left turns
    heading = np.unwrap(path.heading(s))
    xy = path.xy(s)
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    fwd = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    # vibration amplitude grows with speed (none when standing still)
    v_nom = spec.cruise_speed[0]
    amp = np.clip(v / v_nom, 0.0, 1.0)
    amp = gaussian_filter1d(amp, 0.3 * fs)
    bounce_phase = _phase(rng, t, spec.bounce_hz, fs) if spec.bounce_hz > 0 else np.zeros(n)
    sway_phase = 0.5 * bounce_phase + rng.uniform(0, 2 * np.pi)
    # lateral sway and surge of a walker
    lat = spec.sway_lateral * amp * np.sin(sway_phase)
    surge = spec.surge * amp * np.sin(bounce_phase + 0.7)
    xy = xy + lat[:, None] * left + surge[:, None] * fwd
    z = layout.surface_z(xy[:, 0], xy[:, 1]) + spec.ref_height
    z += amp * (_band_noise(rng, n, spec.vib_z, spec.vib_cutoff_hz, fs)
                + spec.bounce_z * (np.sin(bounce_phase) + 0.1 * np.sin(2 * bounce_phase + 0.5)))
    # attitude
    roll = np.zeros(n)
    pitch = np.zeros(n)
    if spec.follows_terrain:
        gx, gy = layout.terrain_gradient(xy[:, 0], xy[:, 1])
        along = gx * np.cos(heading) + gy * np.sin(heading)
        across = -gx * np.sin(heading) + gy * np.cos(heading)  # rise towards the left
        pitch += -np.arctan(along)
        roll += np.arctan(across * np.cos(pitch))
    pitch += -spec.pitch_per_accel * a_long
    roll += spec.roll_per_lat_accel * a_lat
    if spec.lean:
        roll += -np.arctan(a_lat / G)
    d2r = np.pi / 180.0
    roll += amp * (_band_noise(rng, n, spec.vib_roll_deg * d2r, spec.vib_cutoff_hz, fs)
                   + spec.sway_roll_deg * d2r * np.sin(sway_phase + 0.3))
    pitch += amp * (_band_noise(rng, n, spec.vib_pitch_deg * d2r, spec.vib_cutoff_hz, fs)
                    + spec.bounce_pitch_deg * d2r * np.sin(bounce_phase + 1.1))
    yaw = heading + amp * (_band_noise(rng, n, spec.vib_yaw_deg * d2r, spec.vib_cutoff_hz, fs)
                           + spec.sway_yaw_deg * d2r * np.sin(sway_phase - 0.4))
    potholes = np.zeros((0, 4))
    if spec.potholes_per_km > 0:
        dz, dpitch, droll, potholes = _pothole_signals(spec, t, t_fine, s_fine, path.length, seed)
        z += dz
        pitch += dpitch
        roll += droll
    Y = np.column_stack([xy, z, roll, pitch, yaw])
    spline = make_interp_spline(t, Y, k=5)
    t_end = float(t_fine[-1] - PAD_S)
    moving = np.gradient(s_fine, t_fine) > 0.02
    stops = _stop_times(t_fine, moving)
    return BaseTrajectory(
        spline=spline,
        t_end=t_end,
        platform=spec.name,
        l_ref_axis=np.asarray(spec.l_ref_axis, dtype=float),
        route_length=path.length,
        path=path,
        stop_times=stops,
        potholes=tuple(tuple(float(v) for v in row) for row in potholes),
    )


def _pothole_signals(spec: PlatformSpec, t: np.ndarray, t_fine: np.ndarray, s_fine: np.ndarray, length: float,
                     seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(dz, dpitch, droll) (n,) at the sample times t and the potholes (k, 4): time of the front
    wheels' hit s, peak vertical acceleration m/s^2, dip duration s, side (+1 left, -1 right, 0 both).

    A wheel's dip is ``-A (1 - cos(2 pi u / T)) / 2`` for u in [0, T], A = a T^2 / pi^2; the body
    moves by the mean of the two axles' dips, so its vertical acceleration peaks at a; the rear
    wheels follow ``wheelbase`` later along the route.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9071, sum(map(ord, spec.name))]))
    k = int(rng.poisson(spec.potholes_per_km * length / 1000.0))
    s_hole = np.sort(rng.uniform(0.05 * length, 0.95 * length, k))
    accel = rng.uniform(*spec.pothole_accel, k)
    dur = rng.uniform(*spec.pothole_length_s, k)
    side = rng.choice([-1.0, 0.0, 1.0], k)
    s_mono = s_fine + 1e-9 * np.arange(s_fine.size)  # strictly increasing for the inversion s -> t
    t_front = np.interp(s_hole, s_mono, t_fine)
    t_rear = np.interp(s_hole + spec.wheelbase, s_mono, t_fine)
    dz, dpitch, droll = np.zeros(t.size), np.zeros(t.size), np.zeros(t.size)
    for tf, tr, a, T, sd in zip(t_front, t_rear, accel, dur, side):
        amp = a * T * T / np.pi**2  # half of it per axle: the body (dz) peaks at a

        def dip(t0: float, T: float = T, amp: float = amp) -> np.ndarray:
            u = t - t0
            return np.where((u >= 0) & (u <= T), -0.5 * amp * (1.0 - np.cos(2.0 * np.pi * u / T)), 0.0)

        front, rear = dip(tf), dip(tr)
        dz += 0.5 * (front + rear)
        dpitch += -0.5 * (front - rear) / spec.wheelbase  # front down: nose down (+pitch), half through the suspension
        droll += sd * 0.5 * (front + rear) / spec.track
    return dz, dpitch, droll, np.column_stack([t_front, accel, dur, side]) if k else np.zeros((0, 4))


def _stop_times(t: np.ndarray, moving: np.ndarray) -> tuple[float, ...]:
    """Start times of the intervals at rest (after the first motion, before the last)."""
    idx = np.flatnonzero(moving)
    if idx.size == 0:
        return ()
    inner = ~moving[idx[0]:idx[-1] + 1]
    starts = np.flatnonzero(np.diff(inner.astype(int)) == 1) + 1 + idx[0]
    return tuple(float(t[i]) for i in starts)
