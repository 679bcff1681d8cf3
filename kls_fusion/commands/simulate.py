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
    if getattr(args, "float_period", None):
        kwargs["float_periods"] = tuple((float(a), float(b)) for a, b in args.float_period)
    kwargs["variant"] = getattr(args, "variant", "nominal")
    for key, attr in (("noise_factor", "noise_factor"), ("gnss_model", "gnss_model"), ("gnss_tau_s", "gnss_tau"),
                      ("axis_tilt_deg", "axis_tilt_deg"), ("encoder_offset_deg", "encoder_offset_deg")):
        if getattr(args, attr, None) is not None:
            kwargs[key] = getattr(args, attr)
    if getattr(args, "boresight_nominal", None) is not None:
        kwargs["boresight_nominal_deg"] = tuple(float(v) for v in args.boresight_nominal)
    if getattr(args, "stops", None) is not None:
        kwargs["stops"] = int(args.stops)
    if getattr(args, "stop_s", None) is not None:
        kwargs["stop_s"] = float(args.stop_s)
    settings = SimSettings(**kwargs)  # type: ignore[arg-type]
    last = [-1]

    def progress(fraction: float) -> None:
        pct = int(fraction * 100)
        if pct // 10 != last[0] // 10:
            print(f"  {pct:3d} %", flush=True)
        last[0] = pct

    folder = make_folder(args.out)
    print(f"simulating {settings.platform} (seed {settings.seed}, variant {settings.variant}) into {args.out} ...",
          flush=True)
    with lock_folder(folder):
        res = simulate(settings, folder, progress=progress)
    counts = ", ".join(f"{k} {v}" for k, v in res.message_counts.items())
    print(f"  {res.duration_s:.1f} s simulated in {res.wall_time_s:.1f} s wall time")
    print(f"  messages: {counts}")
    v = res.variation
    if v is not None:
        print(f"  variant {v.variant}: IMU noise x{v.noise_factor:.2f}, GNSS model {v.gnss.kind}, "
              f"IMU delay {1e3 * v.imu_delay_s:.1f} ms, nominal boresight {[float(a) for a in v.boresight_nominal_deg]} deg"
              + (f", IMU tilt {v.axis_tilt_deg:.2f} deg" if v.axis_tilt_deg else ""))
    if res.n_pulses:
        print(f"  points: {res.n_points} of {res.n_pulses} pulses ({res.points_per_second:,.0f} points/s)")
    if res.n_reference_points:
        print(f"  reference cloud: {res.n_reference_points} points")
    print(f"  bag: {res.bag_path}\n  config (nominal calibration): {res.config_path}\n  truth: {res.truth_dir}")
    return 0
