"""``kls-fusion process BAG --config FILE --out DIR [--until STEP] [--resume]``."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config
    from kls_fusion.pipeline.process import process

    cfg = load_config(args.config)
    report = process(args.bag, cfg, args.out, until=args.until, resume=args.resume)
    t = report.get("timings_s", {})
    print(f"kls-fusion process: done in {t.get('total', 0.0):.1f} s; results in {args.out}")
    return 0
