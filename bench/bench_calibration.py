"""Rotation calibration on 2-min synthetic recordings: delay / scale / bias errors vs truth.

    .venv/bin/python bench/bench_calibration.py [--seeds 3] [--duration 120]

For true IMU delays of 0, 1, 3, 5 and 10 ms (static base, Earth rate, 400 Hz gyro with
1e-4 rad/s/sqrt(Hz), 100 Hz encoder with 1e-5 rad noise, +-150 deg/s reversing every 15 s
with 0.4 s cosine ramps, S_z = 500 ppm, b = (1, -2, 3) mrad/s, axis tilt (2, -1) mrad) and the
same on a moving base (smooth yaw/roll/pitch rates up to 0.3 rad/s), prints the estimation
errors, the reported 1-sigma and the run time.  The generator is the one
of the tests (kls_fusion/sim/rotation_synth.py).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=120.0)
    args = parser.parse_args()

    from kls_fusion.estimation.calibration.rotation_calibration import calibrate_rotation
    from kls_fusion.sim.rotation_synth import make_recording

    deg = 180.0 / math.pi
    print(f"{'base':7s} {'delay':>6s} {'seed':>4s} | {'d_delay us':>10s} {'sig':>6s} | {'d_S ppm':>8s} {'sig':>6s} | "
          f"{'d_bz mdeg/s':>11s} {'sig':>6s} | {'d_bxy mdeg/s':>13s} | {'d_tilt urad':>12s} | {'s':>5s}")
    worst = {"delay": 0.0, "scale": 0.0, "bias_z": 0.0}
    for base in ("static", "moving"):
        for delay_ms in (0.0, 1.0, 3.0, 5.0, 10.0):
            for seed in range(args.seeds):
                imu, frames, truth = make_recording(duration=args.duration, delay=delay_ms * 1e-3, base=base,
                                                    seed=100 * seed + int(delay_ms))
                t0 = time.perf_counter()
                res = calibrate_rotation(imu, frames, latitude_deg=48.0)
                dt = time.perf_counter() - t0
                dd = res.delay_s - truth["delay"]
                ds = res.gyro_scale_z - truth["scale_z"]
                db = res.gyro_bias - truth["bias"]
                dtilt = res.axis_tilt - truth["tilt"]
                worst["delay"] = max(worst["delay"], abs(dd))
                worst["scale"] = max(worst["scale"], abs(ds))
                if base == "static":
                    worst["bias_z"] = max(worst["bias_z"], abs(db[2]))
                if base == "static":
                    bz = f"{1e3 * deg * db[2]:+11.3f} {1e3 * deg * res.gyro_bias_sigma[2]:6.3f}"
                else:
                    bz = f"{'n/a':>11s} {'':6s}"
                print(f"{res.base_motion:7s} {delay_ms:6.1f} {seed:4d} | "
                      f"{1e6 * dd:+10.2f} {1e6 * res.delay_sigma_s:6.2f} | "
                      f"{1e6 * ds:+8.1f} {1e6 * res.gyro_scale_z_sigma:6.1f} | {bz} | "
                      f"{1e3 * deg * db[0]:+6.2f} {1e3 * deg * db[1]:+6.2f} | "
                      f"{1e6 * dtilt[0]:+5.1f} {1e6 * dtilt[1]:+6.1f} | {dt:5.2f}")
    print(f"worst: delay {1e6 * worst['delay']:.2f} us (target: 100 us), "
          f"scale {1e6 * worst['scale']:.1f} ppm (100 ppm), "
          f"static bias z {1e3 * deg * worst['bias_z']:.3f} mdeg/s (10 mdeg/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
