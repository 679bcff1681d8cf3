"""``kls-fusion process BAG --config FILE --out DIR [--until STEP] [--resume | --overwrite] [--reference F]
[--truth DIR] [--holdout-gnss K] [--control FILE] [--accept-quality]``.

Every run ends with its quality verdict (report.json / report.html ``quality``; the terminal
summary): pass / warn / fail checks with reasons.  A failed verdict ends the command with
:class:`~kls_fusion.errors.QualityError` (exit code 3) after every output is written, unless
``--accept-quality`` is given.  ``--holdout-gnss K`` keeps every K-th used fix out of the
adjustment and reports the trajectory's error there (:mod:`kls_fusion.evaluation.holdout`).

The output folder belongs to one run (:mod:`kls_fusion.pipeline.workspace`): a folder holding
another run's results is refused unless ``--resume`` (the same bag) or ``--overwrite``.

With ``--reference`` (a reference cloud or mesh) and/or ``--truth`` (a simulated dataset's truth
folder: trajectory.tum, scene.ply, reference.laz), the final cloud and trajectory are evaluated
(paper Tables 1 and 2, true-surface distances, trajectory errors) into OUT/evaluation/ and the report.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from kls_fusion.evaluation.evaluate import PreparedReference


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config, replace
    from kls_fusion.errors import ConfigError
    from kls_fusion.evaluation.quality import require_acceptable
    from kls_fusion.io.output_folder import atomic_output
    from kls_fusion.pipeline.process import process

    cfg = load_config(args.config)
    holdout = getattr(args, "holdout_gnss", None)
    if holdout is not None:
        if holdout != 0 and holdout < 2:
            raise ConfigError(f"--holdout-gnss must be 0 (off) or at least 2, got {holdout}")
        cfg = replace(cfg, gnss={"holdout_every": int(holdout)})
    if getattr(args, "control", None):
        cfg = replace(cfg, control={"file": str(args.control)})
    truth = Path(args.truth) if args.truth else None
    reference = Path(args.reference) if args.reference else None
    if truth is not None and not truth.is_dir():
        raise ConfigError(f"--truth must be a simulated dataset's truth folder, got {truth}")
    if reference is None and truth is not None and (truth / "reference.laz").exists():
        reference = truth / "reference.laz"
    evaluate = None
    if reference is not None:
        from kls_fusion.evaluation.evaluate import evaluate_files, prepare_reference, viewpoints_of
        from kls_fusion.io.clouds import is_mesh_file
        from kls_fusion.io.tum import read_tum

        if not reference.exists():
            raise ConfigError(f"--reference {reference}: no such file")
        # the truth's mesh adds true-surface distances to a reference cloud (a mesh reference has them)
        mesh = (truth / "scene.ply" if truth is not None and (truth / "scene.ply").exists()
                and not is_mesh_file(reference) else None)  # fmt: skip

        def evaluate(cloud: Path, trajectory: Path) -> dict[str, Any]:
            out = Path(args.out)
            traj_truth = truth / "trajectory.tum" if truth is not None else None
            # trajectory.tum of base_link (frame.trajectory_frame) against the platform's truth
            final_truth = (truth / "base_trajectory.tum" if truth is not None and cfg.frame.trajectory_frame == "base_link"
                           else traj_truth)
            # read once for the final cloud and (with --gnss-imu-cloud) the step-3 one
            ref = prepare_reference(reference, cloud, mesh=mesh, viewpoints=viewpoints_of(read_tum(trajectory)))
            with atomic_output(out / "evaluation") as folder:  # the folder appears when complete
                rep = evaluate_files(cloud, ref, trajectory=trajectory if final_truth else None, truth=final_truth,
                                     out=folder)
            print(rep["text"])
            result = {k: v for k, v in rep.items() if k != "text"}
            step3_trajectory = out / "gnss_imu" / "trajectory.tum"
            if traj_truth is not None and step3_trajectory.exists():
                step3_cloud = out / "cloud_gnss_imu.laz" if args.gnss_imu_cloud else None
                result["step3"], result["step_comparison"] = _compare_with_step3(
                    result, step3_trajectory, traj_truth, step3_cloud, ref, out / "evaluation_gnss_imu")
            return result

    if args.resume and getattr(args, "overwrite", False):
        raise ConfigError("--resume continues the run in --out, --overwrite replaces it: give one of them")
    report = process(args.bag, cfg, args.out, until=args.until, resume=args.resume,
                     overwrite=getattr(args, "overwrite", False), gnss_imu_cloud=args.gnss_imu_cloud,
                     evaluate=evaluate)
    t = report.get("timings_s", {})
    quality = report.get("quality", {})
    status = str(quality.get("status", "pass"))
    accepted = " (accepted with --accept-quality)" if status == "fail" and args.accept_quality else ""
    print(f"kls-fusion process: done in {t.get('total', 0.0):.1f} s; quality {status}{accepted}; results in {args.out}")
    require_acceptable(quality, accept=bool(getattr(args, "accept_quality", False)), out=args.out)
    return 0


def _compare_with_step3(final: dict[str, Any], trajectory: Path, truth: Path, cloud: Path | None,
                        reference: PreparedReference, out: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:  # fmt: skip
    """The step-3 trajectory (and, when this run wrote it, the step-3 cloud) evaluated like the
    final ones, and the figure-by-figure ratios step 6 / step 3 (printed)."""
    from kls_fusion.evaluation.evaluate import evaluate_files, evaluate_trajectory
    from kls_fusion.evaluation.step_comparison import compare_steps, format_comparison
    from kls_fusion.io.output_folder import atomic_output

    if cloud is not None and cloud.exists():
        with atomic_output(out) as folder:
            step3 = {k: v for k, v in evaluate_files(cloud, reference, trajectory=trajectory, truth=truth,
                                                      out=folder).items() if k != "text"}  # fmt: skip
    else:
        step3 = {"trajectory": evaluate_trajectory(trajectory, truth).summary}
    rows = compare_steps(final, step3)
    print(format_comparison(rows))
    return step3, rows
