"""``kls-fusion simulate``: write a simulated dataset (bag, config, truth) for a platform."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    """Simulate ``--platform`` for ``--duration`` s (default: the full run) into ``--out`` (locked while
    it is written; a folder that holds a dataset already is refused by :func:`simulate`)."""
    from kls_fusion.io.output_folder import lock_folder, make_folder
    from kls_fusion.sim.dataset import SimSettings, simulate

    kwargs: dict[str, object] = {
        "platform": args.platform,
        "duration": args.duration,
        "seed": args.seed,
        "time_convention": args.time_convention,
        "imu_noise": not args.no_imu_noise,
        "gnss_noise": not args.no_gnss_noise,
    }
    if args.points_per_second is not None:
        kwargs["points_per_second"] = float(args.points_per_second)
    if args.imu_delay is not None:
        kwargs["imu_delay_s"] = float(args.imu_delay)
    if args.outage:
        kwargs["outages"] = tuple((float(a), float(b)) for a, b in args.outage)
    settings = SimSettings(**kwargs)  # type: ignore[arg-type]
    last = [-1]

    def progress(fraction: float) -> None:
        pct = int(fraction * 100)
        if pct // 10 != last[0] // 10:
            print(f"  {pct:3d} %", flush=True)
        last[0] = pct

    folder = make_folder(args.out)
    print(f"simulating {settings.platform} (seed {settings.seed}) into {args.out} ...", flush=True)
    with lock_folder(folder):
        res = simulate(settings, folder, progress=progress)
    counts = ", ".join(f"{k} {v}" for k, v in res.message_counts.items())
    print(f"  {res.duration_s:.1f} s simulated in {res.wall_time_s:.1f} s wall time")
    print(f"  messages: {counts}")
    print(f"  points: {res.n_points} of {res.n_pulses} pulses ({res.points_per_second:,.0f} points/s)")
    if res.n_reference_points:
        print(f"  reference cloud: {res.n_reference_points} points")
    print(f"  bag: {res.bag_path}\n  config (nominal calibration): {res.config_path}\n  truth: {res.truth_dir}")
    return 0
