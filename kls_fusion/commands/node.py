"""``kls-fusion node {fusion,recorder} --transport dds --config FILE``: a node without ROS.

A launcher: the node modules sit above the command layer, so they are imported here lazily.
"""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config

    cfg = load_config(args.config)
    if args.which == "fusion":
        from kls_fusion.nodes.fusion_node import run_dds

        return run_dds(cfg, config_path=args.config)
    from kls_fusion.nodes.recorder_node import run_dds as run_recorder

    return run_recorder(cfg, out_dir=args.out, config_path=args.config)
