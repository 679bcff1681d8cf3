"""How honest step 3's 1-sigma are: RMS(error / sigma) over seeds, per calibration component and
for the trajectory, on the analytic GNSS/IMU truth of kls_fusion/sim/gnss_imu_truth.py.

    .venv/bin/python bench/bench_calibration_sigma.py [--seeds 12] [--duration 8] [--ratio 0.7] [--json FILE]

Each seed draws the true calibration from the configured priors (scale factors, IMU delay, GNSS
lever arm, turn-on biases: prior mean + N(0, prior sigma^2)), so that a component the data do not
determine -- held at its prior mean -- has the error its prior claims; the IMU readings and GNSS
fixes are rewritten with those values.  1 = honest; the RMS of k seeds has a relative standard
error of ~1/sqrt(2k) (12 seeds: 20 %).  ``--ratio 0`` turns the observability screening off.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _drawn(seed: int, duration: float, cfg):
    from kls_fusion.geometry.earth import ideal_imu
    from kls_fusion.sim.gnss_imu_truth import make_dataset

    rng = np.random.default_rng(1000 + seed)
    delay = float(cfg.imu.delay_s + rng.normal() * cfg.imu.delay_sigma_s)
    ds = make_dataset(duration, 400.0, 7.0, seed=seed, delay_s=delay)
    gs = rng.normal(size=3) * cfg.imu.gyro.scale_sigma_ppm * 1e-6
    as_ = rng.normal(size=3) * cfg.imu.accel.scale_sigma_ppm * 1e-6
    bg = rng.normal(size=3) * cfg.imu.gyro.turn_on_bias_sigma
    ba = rng.normal(size=3) * cfg.imu.accel.turn_on_bias_sigma
    lg = np.asarray(cfg.extrinsics.l_gnss, float) + rng.normal(size=3) * cfg.extrinsics.l_gnss_sigma
    # rewrite the measurements with the drawn calibration
    t = (ds.imu.t_ns - ds.t0_ns) * 1e-9 - delay
    R = ds.truth.rotation(t)
    p, v, a = ds.truth.position(t), ds.truth.position(t, 1), ds.truth.position(t, 2)
    omega, f = ideal_imu(R, p, v, a, ds.truth.omega_body(t), np.asarray(ds.frame.origin_lla, dtype=float))
    b0g, b0a = ds.gyro_bias[0].copy(), ds.accel_bias[0].copy()
    ds.imu.gyro[:] += (gs - ds.gyro_scale) * omega + (bg - b0g)
    ds.imu.accel[:] += (as_ - ds.accel_scale) * f + (ba - b0a)
    ds.gyro_bias[:] += bg - b0g
    ds.accel_bias[:] += ba - b0a
    tg = ds.seconds(ds.epochs.t_ns)
    ds.epochs.enu[:] += ds.truth.rotation(tg) @ (lg - ds.l_gnss)
    ds.gyro_scale, ds.accel_scale, ds.l_gnss = gs, as_, lg
    return ds


def run(seed: int, duration: float, ratio: float) -> dict[str, np.ndarray]:
    from kls_fusion.config import Config, replace
    from kls_fusion.estimation.spline.trajectory import ACCEL_BIAS, BIAS_ORDER, GYRO_BIAS
    from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu
    from kls_fusion.geometry import so3
    from kls_fusion.sim.gnss_imu_truth import perturbed_init

    cfg = replace(Config(), gnss={"correlated.fraction": 0.0}, imu={"delay_sigma_s": 0.005},
                  solver={"observable_max_sigma_ratio": ratio, "pose_sigma.samples": 32})
    ds = _drawn(seed, duration, cfg)
    res = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds))
    s = res.sigmas
    t_b0 = res.model.bias_grid.control_times(BIAS_ORDER)[0] - ds.delay_s  # physical, s after t0
    out = {
        "gyro_scale": (res.gyro_scale - ds.gyro_scale) / s["gyro_scale"],
        "accel_scale": (res.accel_scale - ds.accel_scale) / s["accel_scale"],
        "imu_delay": np.atleast_1d((res.delay_s - ds.delay_s) / s["imu_delay"][0]),
        "l_gnss": (res.l_gnss - ds.l_gnss) / s["l_gnss"],
        "gyro_bias_turn_on": (res.params[GYRO_BIAS].value[0] - ds.bias_at("gyro", np.array([t_b0]))[0])
        / s["gyro_bias_turn_on"],
        "accel_bias_turn_on": (res.params[ACCEL_BIAS].value[0] - ds.bias_at("accel", np.array([t_b0]))[0])
        / s["accel_bias_turn_on"],
    }
    sp = res.pose_spread
    keep = slice(1, -1)  # the grid's ends sit on the spline's margins
    t_ns = sp.t_ns[keep]
    est, tru = res.poses(t_ns), ds.true_poses(t_ns)
    out["position_enu"] = (est.p - tru.p) / sp.position_sigma()[keep]
    dR = so3.log(so3.quat_to_matrix(est.q) @ np.swapaxes(so3.quat_to_matrix(tru.q), 1, 2))
    out["attitude_enu"] = dR / np.radians(sp.attitude_sigma_deg()[keep])
    out["_observable"] = np.array([e["observable"] for e in res.to_report()["calibration"]["observability"]["parameters"]])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--ratio", type=float, default=0.7)
    ap.add_argument("--json")
    args = ap.parse_args()
    runs = [run(k, args.duration, args.ratio) for k in range(args.seeds)]
    table = {}
    print(f"{args.seeds} seeds, {args.duration:g} s, observable_max_sigma_ratio {args.ratio:g}: RMS(error / sigma)")
    for key in runs[0]:
        if key.startswith("_"):
            continue
        z = np.stack([np.atleast_2d(r[key]).reshape(-1, np.atleast_2d(r[key]).shape[-1]) for r in runs])
        rms = np.sqrt(np.mean(z.reshape(-1, z.shape[-1]) ** 2, axis=0))
        table[key] = rms.tolist()
        print(f"  {key:20s} " + " / ".join(f"{x:.2f}" for x in rms))
    held = np.mean([~r["_observable"] for r in runs], axis=0)
    print("  fraction of seeds held at the prior, per screened component: " + " ".join(f"{x:.2f}" for x in held))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
