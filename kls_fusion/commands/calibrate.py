"""``kls-fusion calibrate BAG --config FILE [--out FRAGMENT.yaml] [--base-motion auto|static|moving]``.

IMU delay, gyro z scale and bias, rotation-axis tilt and x/y biases from the rotating head
(:mod:`kls_fusion.estimation.calibration.rotation_calibration`).  Prints the estimates with 1-sigma and,
with ``--out``, writes a config fragment ``kls_fusion: ros__parameters: imu: {...}`` whose
keys (imu.delay_s, imu.delay_sigma_s, imu.gyro.scale_prior_ppm, imu.gyro.scale_prior_sigma_ppm,
imu.gyro.bias_prior, imu.gyro.bias_prior_sigma) are priors for ``process``: merge it into the
platform config (or load it with ``load_config`` and ``config.replace(cfg, imu=...)``).
Parameters the recording cannot determine keep the config's values.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from kls_fusion.config import Config
    from kls_fusion.estimation.calibration.rotation_calibration import RotationCalibration
    from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples


def latitude_deg(cfg: Config, gnss: GnssFixes | None) -> float | None:
    """Latitude for the Earth-rate correction: frame.origin_lla, else the median of the fixes."""
    import numpy as np

    if cfg.frame.origin_lla:
        return float(cfg.frame.origin_lla[0])
    if gnss is None or len(gnss) == 0:
        return None
    ok = (gnss.status >= 0) & np.all(np.isfinite(gnss.lla), axis=1)
    if not np.any(ok):
        return None
    return float(np.median(gnss.lla[ok, 0]))


def calibrate_from_data(imu: ImuSamples, frames: FrameAngles | None, cfg: Config, *, latitude: float | None,
                        base_motion: str = "auto") -> RotationCalibration:
    """Run the calibration with the settings and priors of ``cfg`` (an effective Config)."""
    from kls_fusion.estimation.calibration.rotation_calibration import RotationCalibrationOptions, calibrate_rotation

    ic = cfg.imu
    options = RotationCalibrationOptions(
        base_motion=base_motion,
        delay0_s=ic.delay_s,
        gyro_saturation=ic.gyro.saturation,
        gyro_noise_density=ic.gyro.noise_density,
        reference_sigma={
            "delay_s": ic.delay_sigma_s,
            "gyro_scale_z": 1e-6 * ic.gyro.scale_sigma_ppm,
            "gyro_bias": ic.gyro.turn_on_bias_sigma,
        },
        imu_topic=cfg.topics.imu,
        frame_topic=cfg.topics.frame_angle,
    )
    return calibrate_rotation(imu, frames, options, latitude_deg=latitude)


def write_fragment(path: str | Path, result: RotationCalibration, cfg: Config, *, source: str = "") -> dict[str, Any]:
    """Write ``result.to_config_fragment(cfg.imu)`` as YAML with the full summary as comments;
    returns the fragment."""
    import yaml

    from kls_fusion.io.output_folder import check_file_target, write_text_atomic

    fragment = result.to_config_fragment(cfg.imu)
    header = [f"# kls-fusion calibrate {source}".rstrip(), "# estimates (1-sigma):"]
    header += [f"#   {line}" for line in result.summary_lines()]
    header.append(f"#   rotation axis in imu: {', '.join(f'{v:.6f}' for v in result.axis_imu)}")
    text = "\n".join(header) + "\n" + yaml.safe_dump(fragment, sort_keys=False)
    check_file_target(path)
    write_text_atomic(path, text)
    return fragment


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config
    from kls_fusion.errors import OutputError
    from kls_fusion.geometry.earth import OMEGA_EARTH
    from kls_fusion.io.output_folder import check_file_target
    from kls_fusion.io.sensor_data import load_sensor_data

    cfg = load_config(args.config)
    if args.out:  # before the recording is read: a wrong --out is told at once
        check_file_target(args.out)
        if Path(args.out).exists() and not getattr(args, "overwrite", False):
            raise OutputError(f"--out {args.out} exists; pass --overwrite to replace it or choose another file")
    data = load_sensor_data(args.bag, cfg, points=False)
    for w in data.warnings:
        print(f"note: {w}", file=sys.stderr)
    lat = latitude_deg(cfg, data.gnss)
    result = calibrate_from_data(
        data.imu, data.frame_angles, cfg, latitude=lat, base_motion=getattr(args, "base_motion", "auto") or "auto"
    )
    print(f"kls-fusion calibrate {args.bag}" + (f" (latitude {lat:.4f} deg)" if lat is not None else ""))
    for line in result.summary_lines():
        print("  " + line)
    if all(math.isfinite(v) for v in result.base_rate_h):
        line = f"  horizontal base rate {math.degrees(math.hypot(*result.base_rate_h)) * 3600:.2f} deg/h"
        if lat is not None:
            line += f" (Earth rate: {math.degrees(OMEGA_EARTH * math.cos(math.radians(lat))) * 3600:.2f} deg/h)"
        print(line)
    if args.out:
        write_fragment(args.out, result, cfg, source=str(args.bag))
        print(f"config fragment written to {args.out}")
    return 0
