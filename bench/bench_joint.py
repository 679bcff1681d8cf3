"""Step 6 (GNSS/IMU/LiDAR adjustment) on a simulated run, through the real chain.

    .venv/bin/python bench/bench_joint.py [--duration 60] [--platform car] [--points-per-second 150000]
        [--data DIR] [--estimate-mount] [--mount-error-cm 5 --mount-error-deg 0.5] [--json OUT]

simulate (or reuse ``--data DIR`` written by ``kls-fusion simulate``) -> load_sensor_data ->
prepare_imu / choose_origin / prepare_gnss -> kalman_initialise -> adjust_gnss_imu (step 3)
-> segments from the encoder -> extract_features per segment from iter_scans (georeferenced
with the step-3 trajectory) -> adjust_joint (step 6); ``--passes N``: features re-extracted
through the previous pass's trajectory and mount and step 6 run again (N - 1 times).  Prints the timing of every stage,
the position / roll / pitch / heading RMSE of step 3 and step 6 against the simulator's
truth (truth/trajectory.tum, physical time), and the scanner calibration (truth,
estimate, 1-sigma) when ``--estimate-mount`` (optionally started ``--mount-error-*`` off
the nominal values in every axis).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _errors(res, truth):  # type: ignore[no-untyped-def]
    from kls_fusion.evaluation.trajectory_errors import trajectory_errors

    lo, hi = res.time_range_ns()
    t = np.arange(lo + int(0.5e9), hi - int(0.5e9), int(1e9 / 50), dtype=np.int64)
    s = trajectory_errors(res.poses(t), truth).summary()
    return {
        "position_3d_rmse_mm": s["position_3d"]["rmse"] * 1e3,
        "position_enu_rmse_mm": [s[f"position_{a}"]["rmse"] * 1e3 for a in ("east", "north", "up")],
        "roll_pitch_heading_rmse_deg": [s[f"{a}_deg"]["rmse"] for a in ("roll", "pitch", "heading")],
    }


def _pass_summary(joint, truth, true_cal, with_mount):  # type: ignore[no-untyped-def]
    from kls_fusion.geometry import so3

    e = _errors(joint, truth)
    out = {"position_3d_rmse_mm": round(e["position_3d_rmse_mm"], 2),
           "heading_rmse_deg": round(e["roll_pitch_heading_rmse_deg"][2], 5),
           "chi2_plane": round(joint.lidar_report["whitened_chi2_per_dof"], 3)}
    if with_mount:
        cal = joint.to_report()["calibration"]
        out["l_scanner_err_mm"] = np.round((joint.l_scanner - np.array(true_cal["l_scanner"])) * 1e3, 2).tolist()
        out["l_scanner_sigma_mm"] = np.round(np.array(cal["l_scanner_sigma_m"]) * 1e3, 2).tolist()
        out["boresight_err_deg"] = np.round(np.degrees(so3.log(np.array(true_cal["M_scanner"]).T @ joint.boresight)), 4).tolist()
        out["boresight_sigma_deg"] = np.round(cal["boresight_sigma_deg"], 4).tolist()
    return out


def _features(bag, cfg, res, mount, frame_angles):  # type: ignore[no-untyped-def]
    """Steps 4-5: plane features of every segment, georeferenced through ``res`` and ``mount``."""
    from kls_fusion.geometry.pose_interpolation import PoseInterpolator
    from kls_fusion.io.sensor_data import iter_scans
    from kls_fusion.lidar.features import PlaneFeatures, extract_features
    from kls_fusion.lidar.segments import make_segments, split_by_segment

    lo, hi = res.time_range_ns()
    traj = PoseInterpolator(res.poses(np.arange(lo, hi, 1_000_000, dtype=np.int64)))
    segments = make_segments(frame_angles, cfg.lidar, t_start_ns=lo, t_end_ns=traj.t_end_ns)
    feats, n_points = [], 0
    for sid, scan in split_by_segment(iter_scans(bag, cfg), segments):
        inside = (scan.t_ns >= traj.t0_ns) & (scan.t_ns <= traj.t_end_ns)
        if not inside.all():
            scan = scan.select(inside)
        if len(scan) < cfg.lidar.features.min_points:
            continue
        n_points += len(scan)
        f, _ = extract_features(scan, traj, mount, cfg.lidar, segment=sid)
        feats.append(f)
    return PlaneFeatures.concat(feats), n_points, len(segments)


def _inputs(bag, cfg, times):  # type: ignore[no-untyped-def]
    """Everything up to step 6: sensor data, Kalman, step 3, features per segment."""
    from kls_fusion.estimation.inertial.kalman import kalman_initialise
    from kls_fusion.estimation.inertial.preprocess import choose_origin, prepare_gnss, prepare_imu
    from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu
    from kls_fusion.io.sensor_data import load_sensor_data
    from kls_fusion.lidar.georeference import ScannerMount

    t0 = time.perf_counter()
    data = load_sensor_data(bag, cfg)
    imu, _ = prepare_imu(data.imu, cfg)
    frame = choose_origin(data.gnss, cfg)
    epochs = prepare_gnss(data.gnss, cfg, frame)
    times["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    kf = kalman_initialise(imu, epochs, data.frame_angles, cfg, frame)
    times["kalman"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    step3 = adjust_gnss_imu(imu, epochs, cfg, frame, kf)
    times["gnss_imu"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    features, n_points, n_segments = _features(bag, cfg, step3, ScannerMount.from_config(cfg), data.frame_angles)
    times["features"] = time.perf_counter() - t0

    return imu, epochs, frame, data.frame_angles, step3, features, n_points, n_segments


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--platform", default="car", choices=("car", "bike", "foot"))
    ap.add_argument("--points-per-second", type=float, default=150_000.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--data", help="a folder written by `kls-fusion simulate` (simulated into it if it has no bag)")
    ap.add_argument("--estimate-mount", action="store_true", help="estimate l_scanner and the boresight")
    ap.add_argument("--mount-error-cm", type=float, default=0.0, help="start l_scanner this far off in every axis")
    ap.add_argument("--mount-error-deg", type=float, default=0.0, help="start the boresight this far off in every axis")
    ap.add_argument("--passes", type=int, default=2, help="feature extraction + step 6 passes (2nd through the 1st's result)")
    ap.add_argument("--json", help="write the figures into this file")
    ap.add_argument("--cache", help="pickle of the inputs of step 6 (step 3, features) of this data and "
                    "these options: reused when it exists")
    args = ap.parse_args()

    import yaml

    from kls_fusion.config import load_config, replace
    from kls_fusion.estimation.steps.joint import adjust_joint
    from kls_fusion.geometry import so3
    from kls_fusion.io.tum import read_tum

    times: dict[str, float] = {}
    data_dir = Path(args.data) if args.data else Path(tempfile.mkdtemp(prefix="kls_bench_joint_")) / "run"
    if not (data_dir / "bag").exists():
        from kls_fusion.sim.dataset import SimSettings, simulate

        t0 = time.perf_counter()
        simulate(SimSettings(platform=args.platform, duration=args.duration, seed=args.seed,
                             points_per_second=args.points_per_second, reference_cloud=False), data_dir)
        times["simulate"] = time.perf_counter() - t0
    bag = data_dir / "bag"
    cfg = load_config(data_dir / "config.yaml")
    if args.estimate_mount:
        ext = cfg.extrinsics
        cfg = replace(cfg, extrinsics={
            "estimate_l_scanner": True, "estimate_boresight": True,
            "l_scanner": (np.array(ext.l_scanner) + args.mount_error_cm * 1e-2).tolist(),
            "boresight_rpy_deg": (np.array(ext.boresight_rpy_deg) + args.mount_error_deg).tolist(),
            # a prior that covers the deliberate error
            "l_scanner_sigma": max(ext.l_scanner_sigma, 2e-2 * args.mount_error_cm),
            "boresight_sigma_deg": max(ext.boresight_sigma_deg, 2.0 * args.mount_error_deg),
        })
        if args.mount_error_cm or args.mount_error_deg:  # the gate must cover the initial error
            cfg = replace(cfg, lidar={"matching.max_distance": max(cfg.lidar.matching.max_distance, 0.3)})
    truth = read_tum(data_dir / "truth" / "trajectory.tum")
    true_cal = yaml.safe_load((data_dir / "truth" / "calibration.yaml").read_text())["extrinsics"]

    cached = None
    if args.cache and Path(args.cache).exists():
        import pickle

        with open(args.cache, "rb") as fh:
            cached = pickle.load(fh)
    if cached is None:
        cached = _inputs(bag, cfg, times)
        if args.cache:
            import pickle

            with open(args.cache, "wb") as fh:
                pickle.dump(cached, fh, protocol=pickle.HIGHEST_PROTOCOL)
    imu, epochs, frame, frame_angles, step3, features, n_points, n_segments = cached

    joint, passes = step3, []
    for k in range(max(1, args.passes)):
        if k:  # re-extract through the previous pass's trajectory and mount
            t0 = time.perf_counter()
            features, n_points, n_segments = _features(bag, cfg, joint, joint.mount, frame_angles)
            times[f"features_{k + 1}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        joint = adjust_joint(imu, epochs, features, cfg, frame, joint, frame_angles=frame_angles)
        times[f"joint_{k + 1}"] = time.perf_counter() - t0
        passes.append(_pass_summary(joint, truth, true_cal, args.estimate_mount))
        print(f"pass {k + 1}: {passes[-1]}", flush=True)

    rep = joint.to_report()
    cal = rep["calibration"]
    out = {
        "data": str(data_dir),
        "n_imu": len(imu),
        "n_points": n_points,
        "n_segments": n_segments,
        "n_features": len(features),
        "times_s": times,
        "step3": _errors(step3, truth),
        "step6": _errors(joint, truth),
        "lidar": {k: rep["lidar"][k] for k in ("n_correspondences_initial", "n_correspondences", "n_planes",
                                                "n_rejected", "offset_rms_mm", "tilt_rms_mrad",
                                                "whitened_chi2_per_dof", "n_segments_with_weak_direction")},
        "passes": passes,
        "outer_rounds": [{k: r.get(k) for k in ("round", "n_correspondences", "lm_iterations", "n_rejected",
                                                "reassociated", "feature_shift_m")} for r in joint.outer],
        "n_unknowns": joint.info["n_unknowns"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    if args.estimate_mount:
        M_true = np.array(true_cal["M_scanner"])
        out["mount"] = {
            "l_scanner_err_mm": ((joint.l_scanner - np.array(true_cal["l_scanner"])) * 1e3).tolist(),
            "l_scanner_sigma_mm": (np.array(cal["l_scanner_sigma_m"]) * 1e3).tolist(),
            "boresight_err_deg": np.degrees(so3.log(M_true.T @ joint.boresight)).tolist(),
            "boresight_sigma_deg": cal["boresight_sigma_deg"],
        }
    for name in ("step3", "step6"):
        e = out[name]
        print(f"{name}: position 3D RMSE {e['position_3d_rmse_mm']:.1f} mm (ENU "
              f"{', '.join(f'{v:.1f}' for v in e['position_enu_rmse_mm'])}), roll/pitch/heading RMSE "
              f"{', '.join(f'{v:.4f}' for v in e['roll_pitch_heading_rmse_deg'])} deg")
    print(f"points {n_points:,}, segments {n_segments}, features {len(features)}, lidar {out['lidar']}")
    print(f"outer rounds {out['outer_rounds']}")
    if "mount" in out:
        m = out["mount"]
        print(f"l_scanner err {np.round(m['l_scanner_err_mm'], 2)} +- {np.round(m['l_scanner_sigma_mm'], 2)} mm; "
              f"boresight err {np.round(m['boresight_err_deg'], 4)} +- {np.round(m['boresight_sigma_deg'], 4)} deg")
    print("times " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items())
          + f"; unknowns {out['n_unknowns']}, peak RSS {out['peak_rss_mb']:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
