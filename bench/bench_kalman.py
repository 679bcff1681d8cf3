"""Benchmark of step 1 (GNSS/INS Kalman filter + RTS smoother): run time, memory, accuracy.

Sources:
  synth  the analytic generator of the tests (kls_fusion/sim/kalman_synth.py): car-like
         path, head turning +-150 deg/s, 400 Hz IMU with noise/bias/scale, 7 Hz GNSS 2 cm white.
  sim    kls_fusion.sim (car platform): bag -> load_sensor_data -> prepare_imu/prepare_gnss ->
         kalman_initialise, compared with DIR/truth/trajectory.tum.  Its GNSS errors are 70 %
         time-correlated (tau 120 s), so the error mean over a run is the GNSS bias, not the
         filter's: mean and standard deviation are printed separately.

    .venv/bin/python bench/bench_kalman.py                       # 7 min synthetic (timing figure)
    .venv/bin/python bench/bench_kalman.py --source sim --duration 60 [--delay 0.003]
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kls_fusion.estimation.inertial.kalman import KalmanWarning, kalman_initialise  # noqa: E402
from kls_fusion.geometry import so3  # noqa: E402


def _report(name: str, t_s: np.ndarray, p: np.ndarray, q: np.ndarray, p_true: np.ndarray, R_true: np.ndarray,
            sig_p: np.ndarray | None = None, sig_a: np.ndarray | None = None) -> None:
    e_p = p - p_true
    e_a = so3.log(R_true @ np.swapaxes(so3.quat_to_matrix(q), 1, 2))
    mm = lambda x: np.array2string(np.asarray(x) * 1e3, precision=1, floatmode="fixed")  # noqa: E731
    deg = lambda x: np.array2string(np.degrees(np.asarray(x)), precision=4, floatmode="fixed")  # noqa: E731
    print(f"  {name:8s} position E/N/U  RMSE {mm(np.sqrt(np.mean(e_p**2, 0)))} mm   mean {mm(e_p.mean(0))}"
          f"   std {mm(e_p.std(0))}   max {mm(np.abs(e_p).max(0))}")
    print(f"  {name:8s} attitude E/N/U  RMSE {deg(np.sqrt(np.mean(e_a**2, 0)))} deg  max {deg(np.abs(e_a).max(0))}")
    if sig_p is not None and sig_a is not None:
        zp = np.sqrt(np.mean((e_p / sig_p) ** 2, 0))
        za = np.sqrt(np.mean((e_a / sig_a) ** 2, 0))
        print(f"  {name:8s} normalized RMS error: position {np.round(zp, 2)}, attitude {np.round(za, 2)}")


def _print_result(res, wall: float) -> None:
    st, a = res.stats, res.alignment
    tm = st["timing_s"]
    print(f"samples {st['samples']}  states {st['states']}  epochs used {st['epochs_used_for_filter']} "
          f"(rejected {st['epochs_rejected']}, forced {st['epochs_forced']})  nodes {st['nodes']}")
    print(f"time: total {wall:.2f} s = alignment {tm['alignment_s']:.2f} + forward {tm['forward_s']:.2f} "
          f"+ smoother {tm['smoother_s']:.2f} (+ result assembly)")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print(f"alignment: {a['method']}, coarse yaw {a['coarse_yaw_deg']:.2f} deg (sigma {a['coarse_heading_sigma_deg']:.2f}),"
          f" chosen hypothesis {a['chosen']} ({a['yaw_deg']:.2f} deg), margin {a['margin']:.0f},"
          f" smoothed initial yaw {a['yaw_smoothed_deg']:.3f} deg")
    print(f"NIS mean {st['nis_mean']:.2f} median {st['nis_median']:.2f}; innovation RMS ENU "
          f"{np.round(np.array(st['innovation_rms_enu']) * 1e3, 1)} mm")


def run_synth(args: argparse.Namespace) -> None:
    from kls_fusion.sim.kalman_synth import SynthSettings, make_dataset

    s = SynthSettings(duration=args.duration, seed=args.seed, yaw0=1.3, head0=-0.4,
                      outages=[(args.duration * 0.5, 20.0)] if args.outage else [])
    t0 = time.perf_counter()
    d = make_dataset(s)
    print(f"synthetic: {args.duration:.0f} s, {len(d.imu)} IMU samples, {len(d.epochs)} GNSS epochs "
          f"(generated in {time.perf_counter() - t0:.1f} s)" + (", one 20 s outage" if args.outage else ""))
    t0 = time.perf_counter()
    res = kalman_initialise(d.imu, d.epochs, d.frame_angles, d.cfg, d.frame)
    wall = time.perf_counter() - t0
    _print_result(res, wall)
    idx = res.imu_index
    _report("RTS", d.t[idx], res.poses.p, res.poses.q, d.p[idx], d.R[idx], res.sigma_position, res.sigma_attitude)
    _report("forward", d.t[idx], res.forward.p, res.forward.q, d.p[idx], d.R[idx])
    print(f"  lever arm {np.round(res.lever_arm, 4)} +- {np.round(res.sigma_lever_arm, 4)} (truth {d.lever})")


def run_sim(args: argparse.Namespace) -> None:
    from kls_fusion.config import load_config, replace
    from kls_fusion.estimation.inertial.preprocess import choose_origin, prepare_gnss, prepare_imu
    from kls_fusion.evaluation.trajectory_errors import interpolate_poses
    from kls_fusion.io.sensor_data import load_sensor_data
    from kls_fusion.io.tum import read_tum
    from kls_fusion.sim.dataset import SimSettings, simulate

    out = Path(args.sim_dir) if args.sim_dir else Path(tempfile.mkdtemp(prefix="bench_kalman_"))
    if not (out / "bag").exists():
        t0 = time.perf_counter()
        simulate(SimSettings(platform="car", duration=args.duration, seed=args.seed, points_per_second=2000.0,
                             reference_cloud=False, write_scene=False), out)
        print(f"simulated car {args.duration:.0f} s into {out} in {time.perf_counter() - t0:.1f} s")
    cfg = load_config(out / "config.yaml")
    if args.delay is not None:
        cfg = replace(cfg, imu={"delay_s": args.delay})
    data = load_sensor_data(out / "bag", cfg)
    imu, _ = prepare_imu(data.imu, cfg)
    frame = choose_origin(data.gnss, cfg)
    epochs = prepare_gnss(data.gnss, cfg, frame)
    print(f"sim: {len(imu)} IMU samples, {len(epochs)} GNSS epochs, imu.delay_s = {cfg.imu.delay_s}")
    t0 = time.perf_counter()
    res = kalman_initialise(imu, epochs, data.frame_angles, cfg, frame)
    wall = time.perf_counter() - t0
    _print_result(res, wall)
    truth = read_tum(out / "truth" / "trajectory.tum")
    t_ref = int(res.poses.t_ns[0])
    tq = (res.poses.t_ns - t_ref) * 1e-9
    p_true, q_true, ok = interpolate_poses(truth, res.poses.t_ns)
    R_true = so3.quat_to_matrix(q_true)
    _report("RTS", tq[ok], res.poses.p[ok], res.poses.q[ok], p_true, R_true,
            res.sigma_position[ok], res.sigma_attitude[ok])
    _report("forward", tq[ok], res.forward.p[ok], res.forward.q[ok], p_true, R_true)
    print(f"  lever arm {np.round(res.lever_arm, 4)} +- {np.round(res.sigma_lever_arm, 4)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=("synth", "sim"), default="synth")
    ap.add_argument("--duration", type=float, default=420.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--outage", action="store_true", help="synth: a 20 s GNSS outage in the middle")
    ap.add_argument("--sim-dir", help="sim: existing or new dataset folder (default: a temp folder)")
    ap.add_argument("--delay", type=float, default=None, help="sim: override imu.delay_s (truth is 0.003)")
    args = ap.parse_args()
    warnings.simplefilter("always", KalmanWarning)
    (run_synth if args.source == "synth" else run_sim)(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
