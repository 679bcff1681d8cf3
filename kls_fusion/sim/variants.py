"""Variants of a simulated run: the nominal one, or mounts, noise levels and GNSS errors drawn per seed.

The config written next to a simulated bag is always the *nominal* one (datasheet noise
densities, CAD lever arms, the design's boresight); the variant decides how far the data's
truth departs from it:

``nominal`` (the default)
    truth = nominal + a few mm / a few 0.01 deg (:func:`kls_fusion.sim.dataset.draw_calibration`),
    datasheet noise, the RTK error model of :class:`~kls_fusion.sim.sensors.GnssSpec`, IMU delay
    3 ms, scale factors 300-800 ppm; the scanner's axes are the imu's (boresight ~0).
``random``
    per seed: the scanner mounted in one of the 24 axis permutations (rotations by multiples
    of 90 deg; the config carries it as ``extrinsics.boresight_rpy_deg``, the truth adds an
    error), lever-arm and boresight errors drawn normal at a fraction 0.3-1 of the config's
    prior sigma (truncated at 2.5 sigma), the IMU delay from the config's prior (0 +- 10 ms),
    scale factors from N(0, 1000 ppm), turn-on biases from the configured sigmas, IMU white
    noise 1-30 times the datasheet density (log-uniform: in-vehicle vibration), a GNSS error
    model among white, Gauss-Markov (correlation time 30-300 s), multipath bursts, float
    periods and a mix of them.
``random-tilt``
    ``random`` plus the head geometry: the IMU tilted 0.1-0.5 deg against the head's rotation
    axis and the encoder's zero 0-1 deg (either sign) off the head frame's x axis.

Explicit settings (``noise_factor``, ``gnss_model``, ``gnss_tau_s``, ``axis_tilt_deg``, ``encoder_offset_deg``,
``boresight_nominal_deg``, ``imu_delay_s``) override the variant's choice.  Every draw comes
from its own random stream of (seed, quantity), so overriding one leaves the others as they were.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError
from kls_fusion.geometry.so3 import euler_zyx_to_matrix
from kls_fusion.sim.sensors import GNSS_MODELS, GnssErrorModel, truncated_normal

VARIANTS = ("nominal", "random", "random-tilt")
#: the config's priors the random variants draw from (the simulator writes these sigmas)
DELAY_PRIOR_SIGMA_S = 0.01
SCALE_PRIOR_SIGMA_PPM = 1000.0
NOMINAL_DELAY_S = 0.003
NOISE_FACTOR_RANGE = (1.0, 30.0)
GNSS_TAU_RANGE_S = (30.0, 300.0)
AXIS_TILT_RANGE_DEG = (0.1, 0.5)
ENCODER_OFFSET_MAX_DEG = 1.0  # random-tilt: |encoder zero offset| up to this
LEVER_FRACTION_RANGE = (0.3, 1.0)
_RANDOM_GNSS = ("white", "gauss_markov", "multipath", "float", "mixed")
_EVENT_START_S = 5.0  # multipath bursts and float periods begin after the static start
_BURST_EVERY_S = 45.0  # mean spacing of multipath bursts
_FLOAT_EVERY_S = 120.0  # mean spacing of float periods


def scanner_permutations() -> np.ndarray:
    """(24, 3) roll, pitch, yaw (deg, multiples of 90) of the 24 rotations that permute axes
    (with signs), M = Rz(yaw) Ry(pitch) Rx(roll); the identity first."""
    angles = (0.0, 90.0, -90.0, 180.0)
    cands = sorted((np.array(r) for r in itertools.product(angles, repeat=3)),
                   key=lambda r: (np.count_nonzero(r), tuple(np.abs(r)), tuple(-r)))
    out: list[np.ndarray] = []
    seen: list[np.ndarray] = []
    for rpy in cands:  # the simplest angles of each of the 24 rotations
        P = axes_matrix(rpy)
        if not any(np.array_equal(P, q) for q in seen):
            seen.append(P)
            out.append(rpy)
    if len(out) != 24:
        raise AssertionError(f"{len(out)} axis permutations, expected 24")
    return np.array(out)


def axes_matrix(rpy_deg: np.ndarray) -> np.ndarray:
    """(3, 3) Rz(y) Ry(p) Rx(r) of a nominal boresight (deg), rounded to exact 0 / +-1 entries
    when the angles are multiples of 90 deg."""
    M = euler_zyx_to_matrix(*np.radians(np.asarray(rpy_deg, dtype=float)))
    r = np.round(M)
    return r + 0.0 if np.allclose(M, r, atol=1e-9) else M


@dataclass(frozen=True, eq=False)
class Variation:
    """What a run's variant drew (see the module doc).

    noise_factor: IMU white noise over the datasheet density; gnss: the GNSS error model;
    boresight_nominal_deg (3,): the design's boresight (the config's); lever_fraction: lever-arm
    and boresight error sigma over the config's prior sigma (0: the nominal variant's few mm);
    imu_delay_s: the true IMU delay; scale_sigma_ppm: sigma of the scale factors (0: the
    nominal 300-800 ppm range); axis_tilt_deg / axis_tilt_azimuth_deg: the IMU's tilt
    against the rotation axis and the direction of its tilt axis in the head's x-y plane;
    encoder_offset_deg: the head angle at an encoder reading of 0 (the encoder reports
    ``theta - encoder_offset``; kls_fusion.geometry.head.HeadModel adds it back).
    """

    variant: str
    noise_factor: float
    gnss: GnssErrorModel
    boresight_nominal_deg: np.ndarray
    lever_fraction: float
    imu_delay_s: float
    scale_sigma_ppm: float
    axis_tilt_deg: float
    axis_tilt_azimuth_deg: float
    encoder_offset_deg: float = 0.0

    @property
    def R_head_imu(self) -> np.ndarray | None:
        """(3, 3) the imu axes in the head's axes (None without a tilt): a rotation by
        ``axis_tilt_deg`` about the head-frame horizontal axis at ``axis_tilt_azimuth_deg``."""
        if self.axis_tilt_deg == 0.0:
            return None
        from kls_fusion.geometry.so3 import exp

        az = math.radians(self.axis_tilt_azimuth_deg)
        return exp(math.radians(self.axis_tilt_deg) * np.array([math.cos(az), math.sin(az), 0.0]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "imu_noise_factor": float(self.noise_factor),
            "boresight_nominal_deg": [float(v) for v in self.boresight_nominal_deg],
            "lever_arm_error_fraction_of_prior": float(self.lever_fraction),
            "imu_delay_s": float(self.imu_delay_s),
            "scale_sigma_ppm": float(self.scale_sigma_ppm),
            "axis_tilt_deg": float(self.axis_tilt_deg),
            "axis_tilt_azimuth_deg": float(self.axis_tilt_azimuth_deg),
            "encoder_offset_deg": float(self.encoder_offset_deg),
            "gnss_model": self.gnss.kind,
        }


def _rng(seed: int, *tags: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 10, *tags]))


def _platform_seed(seed: int, platform: str) -> int:
    """The seed of the variant's draws: the platforms of one seed draw differently."""
    return int(seed) * 1000 + sum(map(ord, platform)) % 1000


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _poisson_events(rng: np.random.Generator, t_end: float, every_s: float, length_s: tuple[float, float]
                    ) -> list[tuple[float, float]]:
    """(start, length) events of a Poisson process of mean spacing ``every_s`` on [5 s, t_end],
    not overlapping (a gap of >= 2 s between them)."""
    out: list[tuple[float, float]] = []
    t = _EVENT_START_S + rng.exponential(every_s)
    while t < t_end:
        length = float(rng.uniform(*length_s))
        out.append((float(t), length))
        t += length + 2.0 + rng.exponential(every_s)
    return out


def draw_gnss_model(kind: str, seed: int, t_end: float, *, randomize: bool, automotive: bool,
                    tau_s: float | None = None) -> GnssErrorModel:
    """The GNSS error model ``kind`` of ``seed`` for a run of ``t_end`` s.

    ``randomize``: the error sizes are drawn (fixed 1-sigma 8-25 mm horizontal, 1.5-2.5 times
    that vertically; the automotive receiver 5-10 cm), otherwise the nominal sizes
    (15 / 30 mm; automotive 70 / 120 mm).  ``tau_s``: the Gauss-Markov correlation time
    (None: 120 s nominal, drawn log-uniform in 30-300 s when randomized).
    """
    if kind not in GNSS_MODELS:
        raise ConfigError(f"simulate: gnss_model must be one of {', '.join(GNSS_MODELS)}, got {kind!r}")
    if tau_s is not None and not tau_s > 0:
        raise ConfigError(f"simulate: gnss_tau_s must be positive, got {tau_s!r}")
    r_size, r_tau, r_frac, r_burst, r_float, r_status = (_rng(seed, 20, i) for i in range(6))
    if randomize:
        sigma_h = float(r_size.uniform(0.05, 0.10)) if automotive else _log_uniform(r_size, 0.008, 0.025)
        sigma_v = sigma_h * float(r_size.uniform(1.5, 2.5))
        tau = _log_uniform(r_tau, *GNSS_TAU_RANGE_S)
        frac = float(r_frac.uniform(0.5, 0.95))
    else:
        sigma_h, sigma_v = (0.07, 0.12) if automotive else (0.015, 0.03)
        tau, frac = 120.0, 0.7
    tau = float(tau_s) if tau_s is not None else tau
    if kind == "white":
        frac = 0.0
    bursts: tuple[tuple[float, float, float], ...] = ()
    if kind in ("multipath", "mixed"):
        ev = _poisson_events(r_burst, t_end, _BURST_EVERY_S, (3.0, 20.0))
        bursts = tuple((s, ln, _log_uniform(r_burst, 0.03, 0.3)) for s, ln in ev)
    floats: tuple[tuple[float, float], ...] = ()
    float_sigma_h = float(r_float.uniform(0.1, 0.4)) if randomize else 0.2
    if kind in ("float", "mixed"):
        floats = tuple(_poisson_events(r_float, t_end, _FLOAT_EVERY_S, (10.0, 40.0)))
    float_status = int(r_status.choice([2, 1])) if randomize else 2
    return GnssErrorModel(kind=kind, sigma_h=sigma_h, sigma_v=sigma_v, correlated_fraction=frac, tau_s=tau,
                          bursts=bursts, floats=floats, float_sigma_h=float_sigma_h,
                          float_sigma_v=1.5 * float_sigma_h, float_status=float_status)


def draw_variation(settings: Any, t_end: float, *, automotive: bool = False) -> Variation:
    """The :class:`Variation` of ``settings`` (a :class:`~kls_fusion.sim.dataset.SimSettings`)
    for a run whose full length is ``t_end`` s (events are drawn over the full run, so a shorter
    run is a prefix of the longer one)."""
    v = settings.variant
    if v not in VARIANTS:
        raise ConfigError(f"simulate: variant must be one of {', '.join(VARIANTS)}, got {v!r}")
    rand = v != "nominal"
    seed = _platform_seed(settings.seed, settings.platform)
    if settings.noise_factor is not None:
        noise = float(settings.noise_factor)
    elif rand:
        noise = _log_uniform(_rng(seed, 1), *NOISE_FACTOR_RANGE)
    else:
        noise = 1.0
    if not noise > 0:
        raise ConfigError(f"simulate: noise_factor must be positive, got {settings.noise_factor!r}")
    kind = settings.gnss_model or (str(_rng(seed, 2).choice(_RANDOM_GNSS)) if rand else "rtk")
    gnss = draw_gnss_model(kind, seed, t_end, randomize=rand, automotive=automotive, tau_s=settings.gnss_tau_s)
    perms = scanner_permutations()
    if settings.boresight_nominal_deg is not None:
        bore = np.asarray(settings.boresight_nominal_deg, dtype=float)
        if bore.shape != (3,) or not np.all(np.isfinite(bore)):
            raise ConfigError(f"simulate: boresight_nominal_deg must be 3 angles in deg, got {settings.boresight_nominal_deg!r}")
    elif rand and not automotive:
        bore = perms[int(_rng(seed, 3).integers(len(perms)))]
    else:
        bore = np.zeros(3)
    lever = float(_rng(seed, 4).uniform(*LEVER_FRACTION_RANGE)) if rand else 0.0
    if settings.imu_delay_s is not None:
        delay = float(settings.imu_delay_s)
    elif rand:
        delay = float(truncated_normal(_rng(seed, 5), 1)[0]) * DELAY_PRIOR_SIGMA_S
    else:
        delay = NOMINAL_DELAY_S
    tilt_rng = _rng(seed, 6)
    tilt = float(tilt_rng.uniform(*AXIS_TILT_RANGE_DEG)) if v == "random-tilt" else 0.0
    azimuth = float(tilt_rng.uniform(0.0, 360.0))
    if settings.axis_tilt_deg is not None:
        tilt = float(settings.axis_tilt_deg)
    if not 0.0 <= tilt <= 5.0:
        raise ConfigError(f"simulate: axis_tilt_deg must be within 0-5 deg, got {tilt!r}")
    offset = float(_rng(seed, 7).uniform(-ENCODER_OFFSET_MAX_DEG, ENCODER_OFFSET_MAX_DEG)) if v == "random-tilt" else 0.0
    if settings.encoder_offset_deg is not None:
        offset = float(settings.encoder_offset_deg)
    if not (math.isfinite(offset) and abs(offset) <= 180.0):
        raise ConfigError(f"simulate: encoder_offset_deg must be within -180..180 deg, got {offset!r}")
    return Variation(variant=v, noise_factor=noise, gnss=gnss, boresight_nominal_deg=bore, lever_fraction=lever,
                     imu_delay_s=delay, scale_sigma_ppm=SCALE_PRIOR_SIGMA_PPM if rand else 0.0,
                     axis_tilt_deg=tilt, axis_tilt_azimuth_deg=azimuth, encoder_offset_deg=offset)
