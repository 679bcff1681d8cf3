"""``kls-fusion campaign CAMPAIGN.yaml [--out DIR] [--workers N | --scheduler ADDRESS] [--resume | --overwrite]``.

The runs of the campaign file (:mod:`kls_fusion.campaign.spec`) are processed as Dask tasks on an
embedded ``LocalCluster`` of ``--workers`` workers, or on the cluster of ``--scheduler``; the
runs are adjusted together on their shared planes, and one tiled cloud, the corrected trajectories
and OUT/campaign.json + campaign.html are written (:mod:`kls_fusion.campaign.driver`).  Dask is
the optional extra ``kls_fusion[campaign]``.
"""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from kls_fusion.campaign.driver import run_campaign, start_client
    from kls_fusion.campaign.spec import load_campaign
    from kls_fusion.errors import ConfigError

    spec = load_campaign(args.campaign)
    out = Path(args.out) if args.out else spec.output
    if out is None:
        raise ConfigError(f"campaign file {spec.source}: give campaign.output or --out")
    client, close = start_client(args.scheduler, int(args.workers))
    try:
        report = run_campaign(spec, out, client, resume=bool(args.resume), overwrite=bool(args.overwrite))
    finally:
        close()
    adj = report["adjustment"]
    rms = adj.get("discrepancy_rms_mm", {}) if isinstance(adj, dict) else {}
    excluded = report["excluded"]
    print(f"kls-fusion campaign: {len(spec.runs)} runs ({len(excluded) if isinstance(excluded, dict) else 0} excluded), "
          f"inter-run discrepancy {rms.get('before', 'n/a')} -> {rms.get('after', 'n/a')} mm RMS; results in {out}")
    return 0
