"""``kls-fusion export``: the command line of :mod:`kls_fusion.pipeline.export`."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    """Re-write a finished output folder's cloud and trajectory in another CRS or format."""
    from kls_fusion.pipeline.export import export

    done = export(args.out, args.crs, fmt=args.format, dest=args.dest, overwrite=args.overwrite)
    for name, info in done["files"].items():
        count = info.get("points", info.get("poses"))
        print(f"  {name}: {count} {'points' if 'points' in info else 'poses'}, {info['to']}")
    return 0
