"""``kls-fusion demo``: simulate a dataset, process it (steps 2-7), evaluate against the truth.

Prints the evaluation of the GNSS/IMU-only cloud (step 3) and of the final holistic cloud
(step 6) next to the paper's figures, and where the report is.  Everything lands in --out:
``sim/`` (the dataset), ``run/`` (the processing outputs and report.html),
``eval_gnss_imu/`` and ``eval_final/`` (tables, coloured clouds, plots), ``demo.json``.
A folder holding an earlier demo is refused unless ``--overwrite``.

``--control``: the simulator's control surfaces of the scene (:mod:`kls_fusion.sim.control`:
``CONTROL_SURFACES`` patches with a 3 mm survey error, up to ``CHECK_SURFACES`` of them held out as check
surfaces) go to ``sim/control.geojson``; the run is repeated with them into ``run_control/`` (steps
2-5 reused from ``run/``), evaluated into ``eval_control/``, and the table gains the row with control
and the control and check surfaces' residuals (:mod:`kls_fusion.commands.demo_control`).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

# the paper's robust (5/95 trimmed) RMSE against its TLS reference, cm (paper Table 1)
PAPER_ACCURACY_CM = {"car": 1.46, "bike": 0.94, "foot": 1.19}
PAPER_PRECISION_MM = 5.0  # "< 5 mm precision on planes" (paper Table 2)
DEMO_POINTS_PER_SECOND = 100_000.0


def _trimmed(section: dict[str, Any] | None, key: str = "rmse") -> float:
    if not section:
        return float("nan")
    return float(section["stats"]["5-95"][key])


def _planar(section: dict[str, Any] | None) -> float:
    if not section or not section.get("planar_stats"):
        return float("nan")
    return float(section["planar_stats"]["5-95"]["rmse"])


def _row(name: str, ev: dict[str, Any], traj: dict[str, Any] | None) -> dict[str, float | str]:
    return {
        "name": name,
        "accuracy_rmse_5_95_cm": 100 * _trimmed(ev.get("accuracy")),
        "true_surface_planar_rmse_5_95_cm": 100 * _planar(ev.get("mesh")),
        "precision_sd_5_95_mm": 1000 * _trimmed(ev.get("precision"), "sd"),
        "position_rmse_cm": float("nan") if traj is None else 100 * traj["position_3d"]["rmse"],
        "position_about_gnss_datum_cm": (100 * traj["about_gnss_datum"]["position_3d_rmse_m"]
                                         if traj and "about_gnss_datum" in traj else float("nan")),
        "heading_rmse_deg": float("nan") if traj is None else traj["heading_deg"]["rmse"],
    }


def format_rows(platform: str, rows: list[dict[str, Any]]) -> str:
    head = (f"{'':<26}{'Table 1 RMSE':>14}{'true surface':>14}{'Table 2 SD':>12}{'position':>10}{'about':>10}"
            f"{'heading':>10}\n"
            f"{'':<26}{'5/95 [cm]':>14}{'5/95 [cm]':>14}{'5/95 [mm]':>12}{'RMSE[cm]':>10}{'datum[cm]':>10}"
            f"{'RMSE[deg]':>10}")
    lines = [head]
    for r in rows:
        lines.append(f"{r['name']:<26}{r['accuracy_rmse_5_95_cm']:>14.2f}{r['true_surface_planar_rmse_5_95_cm']:>14.2f}"
                     f"{r['precision_sd_5_95_mm']:>12.1f}{r['position_rmse_cm']:>10.2f}"
                     f"{r['position_about_gnss_datum_cm']:>10.2f}{r['heading_rmse_deg']:>10.3f}")
    lines.append(f"{'paper (' + platform + ', TLS ref.)':<26}{PAPER_ACCURACY_CM[platform]:>14.2f}{'':>14}"
                 f"{'< ' + format(PAPER_PRECISION_MM, '.0f'):>12}")
    lines.append("about datum: the position RMSE after removing the run's mean GNSS error (its fixed epochs),\n"
                 "an absolute offset that only GNSS observes and no estimator removes")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from kls_fusion.io.output_folder import claim_folder, write_text_atomic

    out = Path(args.out)
    with claim_folder(out, DEMO_OUTPUTS, overwrite=getattr(args, "overwrite", False)):
        return _demo(args, out, write_text_atomic)


DEMO_OUTPUTS = ("sim", "run", "eval_gnss_imu", "eval_final", "demo.json", "run_control", "eval_control")


def _demo(args: argparse.Namespace, out: Path, write_text_atomic: Any) -> int:
    from kls_fusion.config import load_config
    from kls_fusion.evaluation.evaluate import evaluate_files, prepare_reference, viewpoints_of
    from kls_fusion.evaluation.step_comparison import compare_steps, format_comparison
    from kls_fusion.io.tum import read_tum
    from kls_fusion.pipeline.process import process
    from kls_fusion.sim.dataset import SimSettings, simulate

    t0 = time.perf_counter()
    sim_dir = out / "sim"
    print(f"[demo] simulating {args.platform} for {args.duration:.0f} s -> {sim_dir}", file=sys.stderr)
    settings = SimSettings(platform=args.platform, duration=args.duration, seed=getattr(args, "seed", 1),
                           points_per_second=DEMO_POINTS_PER_SECOND)
    sim = simulate(settings, sim_dir)
    t_sim = time.perf_counter() - t0
    cfg = load_config(sim_dir / "config.yaml")
    run_dir = out / "run"
    process(sim_dir / "bag", cfg, run_dir, gnss_imu_cloud=True)
    t_proc = time.perf_counter() - t0 - t_sim
    truth = sim_dir / "truth"
    rows, evals = [], {}
    ref = prepare_reference(truth / "reference.laz", run_dir / "cloud.laz", mesh=truth / "scene.ply",
                            viewpoints=viewpoints_of(read_tum(run_dir / "trajectory.tum")))  # read once for both
    for name, cloud, traj in (("GNSS/IMU (step 3)", "cloud_gnss_imu.laz", "gnss_imu/trajectory.tum"),
                              ("GNSS/IMU/LiDAR (final)", "cloud.laz", "trajectory.tum")):
        key = "eval_gnss_imu" if "step 3" in name else "eval_final"
        print(f"[demo] evaluating {cloud}", file=sys.stderr)
        ev = evaluate_files(run_dir / cloud, ref, trajectory=run_dir / traj, truth=truth / "trajectory.tum",
                            out=out / key)
        evals[key] = {k: v for k, v in ev.items() if k != "text"}
        rows.append(_row(name, ev, ev.get("trajectory")))
    t_eval = time.perf_counter() - t0 - t_sim - t_proc
    control_text = ""
    control_summary: dict[str, object] = {}
    if getattr(args, "control", False):
        from kls_fusion.commands.demo_control import run_with_control

        ev, control_summary, control_text = run_with_control(sim, sim_dir, cfg, out, ref)
        evals["eval_control"] = ev
        rows.append(_row("GNSS/IMU/LiDAR + control", ev, ev.get("trajectory")))
    table = format_rows(args.platform, rows)
    comparison = compare_steps(evals["eval_final"], evals["eval_gnss_imu"])
    summary = {"platform": args.platform, "duration_s": args.duration, "seed": settings.seed, "rows": rows,
               "step_comparison": comparison, "control": control_summary,
               "seconds": {"simulate": t_sim, "process": t_proc, "evaluate": t_eval}}
    write_text_atomic(out / "demo.json", json.dumps(summary, indent=2))
    print(table)
    if control_text:
        print("\n" + control_text)
    print("\n" + format_comparison(comparison))
    print(f"\nsimulate {t_sim:.0f} s, process {t_proc:.0f} s, evaluate {t_eval:.0f} s")
    print(f"report: {run_dir / 'report.html'}")
    return 0
