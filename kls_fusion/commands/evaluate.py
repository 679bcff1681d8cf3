"""``kls-fusion evaluate``: the command line of :mod:`kls_fusion.evaluation.evaluate`."""
from __future__ import annotations

import argparse
from pathlib import Path

from kls_fusion.errors import ConfigError
from kls_fusion.evaluation.evaluate import EVALUATE_OUTPUTS, evaluate_files
from kls_fusion.io.output_folder import claim_folder


def _check_args(args: argparse.Namespace) -> None:
    if not args.voxel > 0:
        raise ConfigError(f"--voxel must be > 0 m, got {args.voxel}")
    if args.min_points < 3:
        raise ConfigError(f"--min-points must be >= 3, got {args.min_points}")
    if not args.max_distance > 0:
        raise ConfigError(f"--max-distance must be > 0 m, got {args.max_distance}")
    if bool(getattr(args, "trajectory", None)) != bool(getattr(args, "truth", None)):
        raise ConfigError("--trajectory and --truth go together")




def run(args: argparse.Namespace) -> int:
    """CLI entry point: print the tables, write outputs to --out (a folder holding an earlier
    evaluation is refused unless --overwrite)."""
    from contextlib import nullcontext

    _check_args(args)
    lock = claim_folder(args.out, EVALUATE_OUTPUTS, overwrite=getattr(args, "overwrite", False)) if args.out else None
    with lock if lock is not None else nullcontext():
        report = evaluate_files(
            args.cloud,
            args.reference,
            voxel=args.voxel,
            min_points=args.min_points,
            max_distance=args.max_distance,
            mesh=getattr(args, "mesh", None),
            trajectory=args.trajectory,
            truth=args.truth,
            out=args.out,
        )
    print(report["text"])
    if args.out:
        print(f"\nwrote {Path(args.out) / 'evaluation.json'} and figures")
    return 0
