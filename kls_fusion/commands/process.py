"""``kls-fusion process BAG --config FILE --out DIR [--until STEP] [--resume] [--reference F] [--truth DIR]``.

With ``--reference`` (a reference cloud or mesh) and/or ``--truth`` (a simulated dataset's truth
folder: trajectory.tum, scene.ply, reference.laz), the final cloud and trajectory are evaluated
(paper Tables 1 and 2, true-surface distances, trajectory errors) into OUT/evaluation/ and the report.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config
    from kls_fusion.errors import ConfigError
    from kls_fusion.pipeline.process import process

    cfg = load_config(args.config)
    truth = Path(args.truth) if args.truth else None
    reference = Path(args.reference) if args.reference else None
    if truth is not None and not truth.is_dir():
        raise ConfigError(f"--truth must be a simulated dataset's truth folder, got {truth}")
    if reference is None and truth is not None and (truth / "reference.laz").exists():
        reference = truth / "reference.laz"
    evaluate = None
    if reference is not None:
        from kls_fusion.commands.evaluate import evaluate_files

        def evaluate(cloud: Path, trajectory: Path) -> dict[str, Any]:
            mesh = truth / "scene.ply" if truth is not None and (truth / "scene.ply").exists() else None
            traj_truth = truth / "trajectory.tum" if truth is not None else None
            rep = evaluate_files(cloud, reference, mesh=mesh, trajectory=trajectory if traj_truth else None,
                                 truth=traj_truth, out=Path(args.out) / "evaluation")
            print(rep["text"])
            return {k: v for k, v in rep.items() if k != "text"}

    report = process(args.bag, cfg, args.out, until=args.until, resume=args.resume,
                     gnss_imu_cloud=args.gnss_imu_cloud, evaluate=evaluate)
    t = report.get("timings_s", {})
    print(f"kls-fusion process: done in {t.get('total', 0.0):.1f} s; results in {args.out}")
    return 0
