"""``kls-fusion allan BAG --topic /imu/data [--out DIR]``: Allan deviation of a static recording.

Prints N (white noise), B (bias instability) and K (rate random walk) per axis for gyro and
accelerometer; with ``--out`` writes DIR/allan.png (log-log curves with the fitted model),
DIR/allan.csv (tau and adev per axis) and DIR/allan.yaml, a config fragment with
imu.gyro.noise_density, imu.gyro.bias_random_walk, imu.gyro.bias_instability and the accel
ditto (largest axis; parameters the recording does not resolve are left out).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

IMU_TYPE = "sensor_msgs/msg/Imu"
CHUNK = 20000


def read_imu(bag: str | Path, topic: str) -> Any:
    """All ImuSamples of ``topic``, converted in chunks straight from the serialized messages."""
    from kls_fusion.errors import BagError
    from kls_fusion.io.bags import BagReader
    from kls_fusion.types import ImuSamples
    from msg_adapters.raw import imu_from_raw

    with BagReader(bag) as reader:
        info = reader.require(topic, IMU_TYPE)
        if info.count == 0:
            raise BagError(f"bag {reader.path}: topic {topic} has no messages")
        fmt = reader.format
        parts: list[Any] = []
        chunk: list[bytes] = []
        done = 0
        for _, _, raw, _ in reader.raw_messages([topic]):
            chunk.append(raw)
            if len(chunk) >= CHUNK:
                parts.append(imu_from_raw(chunk, fmt=fmt, topic=topic, first_index=done))
                done += len(chunk)
                chunk = []
        if chunk:
            parts.append(imu_from_raw(chunk, fmt=fmt, topic=topic, first_index=done))
    return ImuSamples.concat(parts)


def plot_allan(report: Any, path: Any) -> None:
    """Log-log Allan deviation of gyro and accelerometer with the fitted model (PNG; a path or a binary file)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    colours = ("tab:red", "tab:green", "tab:blue")
    for ax, curve, params, title, unit in (
        (axes[0], report.gyro_curve, report.gyro, "gyroscope", "rad/s"),
        (axes[1], report.accel_curve, report.accel, "accelerometer", "m/s$^2$"),
    ):
        tau = curve.tau_s
        model = params.model_adev(tau)
        for i, name in enumerate("xyz"):
            label = (f"{name}: N={params.white[i]:.3g} B={params.bias_instability[i]:.3g} "
                     f"K={params.random_walk[i]:.3g}")
            ax.loglog(tau, curve.adev[:, i], color=colours[i], lw=1.2, label=label)
            ax.loglog(tau, model[:, i], color=colours[i], lw=0.8, ls="--")
        ax.axvline(1.0, color="0.6", lw=0.6, ls=":")
        ax.axvline(3.0, color="0.6", lw=0.6, ls=":")
        ax.set_xlabel("cluster time tau [s]")
        ax.set_ylabel(f"Allan deviation [{unit}]")
        ax.set_title(f"{title} ({report.topic}, {curve.duration_s / 3600.0:.2f} h at {curve.rate_hz:.0f} Hz)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_xlim(tau[0] * 0.8, tau[-1] * 1.25)
        ax.set_ylim(np.nanmin(curve.adev) * 0.5, np.nanmax(curve.adev) * 2.0)
    fig.suptitle("overlapping Allan deviation (solid) and fitted N/B/K model (dashed)")
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def write_outputs(report: Any, out: str | Path, *, source: str = "") -> dict[str, Path]:
    """allan.png, allan.csv and allan.yaml in ``out``; returns their paths."""
    import numpy as np
    import yaml

    from kls_fusion.io.output_folder import atomic_output, make_folder, write_text_atomic

    out = make_folder(out)
    paths = {"png": out / "allan.png", "csv": out / "allan.csv", "yaml": out / "allan.yaml"}
    with atomic_output(paths["png"]) as tmp, open(tmp, "wb") as fh:
        plot_allan(report, fh)
    g, a = report.gyro_curve, report.accel_curve
    n = min(g.tau_s.shape[0], a.tau_s.shape[0])
    table = np.column_stack([g.tau_s[:n], g.adev[:n], a.adev[:n], g.edf[:n]])
    with atomic_output(paths["csv"]) as tmp, open(tmp, "wb") as fh:
        np.savetxt(fh, table, delimiter=",", fmt="%.9g",
                   header="tau_s,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z,edf_white", comments="")
    header = [f"# kls-fusion allan {source}".rstrip()] + [f"#   {line}" for line in report.summary_lines()]
    write_text_atomic(paths["yaml"], "\n".join(header) + "\n" + yaml.safe_dump(report.to_config_fragment(),
                                                                              sort_keys=False))
    return paths


ALLAN_OUTPUTS = ("allan.png", "allan.csv", "allan.yaml")


def run(args: argparse.Namespace) -> int:
    from contextlib import nullcontext

    from kls_fusion.errors import BagError
    from kls_fusion.estimation.calibration.allan import analyze_imu_noise
    from kls_fusion.io.output_folder import claim_folder

    if not Path(args.bag).exists():
        raise BagError(f"bag {args.bag} does not exist")
    # the folder is checked and locked before the recording is read (an hours-long analysis)
    lock = claim_folder(args.out, ALLAN_OUTPUTS, overwrite=getattr(args, "overwrite", False)) if args.out else None
    with lock if lock is not None else nullcontext():
        imu = read_imu(args.bag, args.topic)
        report = analyze_imu_noise(imu, topic=args.topic)
        print(f"kls-fusion allan {args.bag}")
        for line in report.summary_lines():
            print("  " + line)
        if args.out:
            paths = write_outputs(report, args.out, source=f"{args.bag} --topic {args.topic}")
            print(f"written: {', '.join(str(p) for p in paths.values())}")
    return 0
