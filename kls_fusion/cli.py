"""``kls-fusion`` command line: the parsers only; each subcommand runs ``kls_fusion.commands.<name>.run``.

Heavy imports happen inside the commands.  Every :class:`~kls_fusion.errors.KlsError`
is caught here and printed as one paragraph; the exit code is the error's (``kls_fusion.errors``:
1 bad input, 3 quality control failed, 4 output folder in use); ``--debug`` shows the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import textwrap
import warnings
from collections.abc import Sequence
from typing import TextIO

from kls_fusion.pipeline.step_records import STEPS

PLATFORMS = ("car", "bike", "foot")
SIM_PLATFORMS = PLATFORMS + ("automotive",)  # automotive: a plain GNSS/IMU car (no head, no scanner)
SIM_VARIANTS = ("nominal", "random", "random-tilt")
GNSS_MODELS = ("rtk", "white", "gauss_markov", "multipath", "float", "mixed")


def _add_config(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--config", required=required, help="ROS 2 parameter YAML (kls_fusion: ros__parameters: ...)")


class _VersionAction(argparse.Action):
    """``--version``: the package version and commit, looked up only when asked for."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        from kls_fusion.version import describe

        print(f"kls-fusion {describe()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kls-fusion",
        description="Holistic GNSS/IMU/LiDAR trajectory and calibration for kinematic laser scanning.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--version", action=_VersionAction, nargs=0, help="show the version and commit, then exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="write a simulated dataset with exact truth")
    p.add_argument("--platform", choices=SIM_PLATFORMS, default="car",
                   help="car, bike, foot (rotating head + scanner) or automotive (GNSS/IMU only)")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds (default: the platform's full run; automotive 480)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--points-per-second", type=float, default=None)
    p.add_argument("--time-convention", default="relative_s",
                   choices=("relative_s", "relative_ns", "absolute_s"),
                   help="per-point time convention of the PointCloud2 messages")
    p.add_argument("--imu-delay", type=float, default=None, help="true IMU delay in s (default: platform's)")
    p.add_argument("--outage", type=float, nargs=2, action="append", metavar=("START", "LENGTH"),
                   help="GNSS outage START s after the beginning, LENGTH s long (repeatable)")
    p.add_argument("--no-imu-noise", action="store_true",
                   help="error-free IMU readings (no noise, biases or scale factors; the delay stays)")
    p.add_argument("--no-gnss-noise", action="store_true",
                   help="error-free GNSS fixes (the reported covariances stay as they would be)")
    p.add_argument("--variant", choices=SIM_VARIANTS, default="nominal",
                   help="nominal: the design's mounts and datasheet noise, truth a few mm off; random: mounts "
                        "(incl. 90 deg scanner axis permutations), IMU delay / scale / biases, noise level and "
                        "GNSS error model drawn per seed from the configured priors; random-tilt: random plus an "
                        "IMU tilted up to 0.5 deg against the rotation axis and the encoder zero up to 1 deg off. The config stays nominal")
    p.add_argument("--noise-factor", type=float, default=None,
                   help="IMU white noise over the datasheet density (default: the variant's; random 1-30)")
    p.add_argument("--gnss-model", choices=GNSS_MODELS, default=None,
                   help="GNSS error model (default: the variant's; nominal rtk, random drawn)")
    p.add_argument("--gnss-tau", type=float, default=None, help="GNSS Gauss-Markov correlation time, s")
    p.add_argument("--axis-tilt-deg", type=float, default=None,
                   help="IMU tilt against the head's rotation axis, deg (default: the variant's; random-tilt 0.1-0.5)")
    p.add_argument("--encoder-offset-deg", type=float, default=None,
                   help="head angle at an encoder reading of 0, deg (default: the variant's; random-tilt within +-1)")
    p.add_argument("--boresight-nominal", type=float, nargs=3, default=None, metavar=("ROLL", "PITCH", "YAW"),
                   help="the scanner's design boresight in deg (e.g. a 90 deg axis permutation), written to "
                        "the config; the truth adds the variant's error")
    p.add_argument("--stops", type=int, default=None, metavar="N",
                   help="N stops spread evenly over the run (default: the platform's random traffic stops)")
    p.add_argument("--stop-s", type=float, default=None, metavar="S",
                   help="length of each --stops stop, s (default 20); the head keeps rotating")
    p.add_argument("--float-period", type=float, nargs=2, action="append", metavar=("START", "LENGTH"),
                   help="GNSS float period START s after the beginning, LENGTH s long (repeatable)")
    p.add_argument("--out", required=True)

    p = sub.add_parser("info", help="topics, rates, gaps, fix status and clock checks of a bag")
    p.add_argument("bag")
    _add_config(p)

    p = sub.add_parser("process", help="run the workflow (steps 2-7) on a bag")
    p.add_argument("bag")
    _add_config(p, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--until", choices=STEPS, default="cloud", help="last step to run")
    p.add_argument("--resume", action="store_true", help="reuse saved outputs of earlier steps (the same bag)")
    p.add_argument("--overwrite", action="store_true", help="replace another run's results in --out")
    p.add_argument("--gnss-imu-cloud", action="store_true",
                   help="also write cloud_gnss_imu.laz through the step-3 trajectory (for comparison)")
    p.add_argument("--reference", help="reference cloud or mesh to evaluate against")
    p.add_argument("--truth", help="truth folder of a simulated dataset (DIR/truth)")
    p.add_argument("--holdout-gnss", type=int, default=None, metavar="K",
                   help="cross-validation: keep every K-th used GNSS fix (K >= 2) out of the adjustment and report "
                        "the trajectory's error at those fixes beside a cubic interpolation of the kept ones")
    p.add_argument("--accept-quality", action="store_true",
                   help="end with exit code 0 even when quality control fails (the report still says fail)")
    p.add_argument("--control", metavar="FILE",
                   help="ground control for step 6 (config control.file): control points / surfaces (.csv, "
                        ".geojson) or a static reference scan (.las, .laz, .ply)")

    p = sub.add_parser("campaign", help="many runs over one area as Dask tasks, adjusted together and tiled")
    p.add_argument("campaign", help="campaign YAML (runs with their bag and config; shared frame, control, tiling)")
    p.add_argument("--out", help="campaign output folder (default: campaign.output in the file)")
    p.add_argument("--workers", type=int, default=2, help="workers of the embedded Dask LocalCluster (default 2)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786) instead")
    p.add_argument("--resume", action="store_true", help="skip complete runs, resume unfinished ones")
    p.add_argument("--overwrite", action="store_true", help="replace the campaign's results in --out")

    p = sub.add_parser("export", help="a finished output folder's cloud and trajectory in another CRS or format")
    p.add_argument("out", help="output folder of a complete kls-fusion process run")
    p.add_argument("--crs", required=True,
                   help="target CRS: 0 = map ENU, an EPSG code, 'EPSG:25832+7837', WKT or PROJ JSON")
    p.add_argument("--format", choices=("laz", "las", "copc"), default="laz", help="cloud format (default laz)")
    p.add_argument("--dest", help="folder for the exported files (default OUT/export_<crs>)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of an earlier export in --dest")

    p = sub.add_parser("evaluate", help="cloud accuracy/precision vs a reference (paper Tables 1, 2)")
    p.add_argument("--cloud", required=True)
    p.add_argument("--reference", required=True)
    p.add_argument("--voxel", type=float, default=0.25)
    p.add_argument("--min-points", type=int, default=16)
    p.add_argument("--max-distance", type=float, default=0.25)
    p.add_argument("--mesh", help="truth mesh (.ply) for exact true-surface distances besides a reference cloud")
    p.add_argument("--trajectory")
    p.add_argument("--truth")
    p.add_argument("--out", help="folder for tables, coloured cloud and plots")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier evaluation in --out")

    p = sub.add_parser("calibrate", help="IMU delay, gyro scale/bias from the frame rotation")
    p.add_argument("bag")
    _add_config(p, required=True)
    p.add_argument("--out", help="config fragment to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--base-motion", choices=("auto", "static", "moving"), default="auto",
                   help="base during the recording (auto: decided from the gyro residuals)")

    p = sub.add_parser("allan", help="Allan deviation of a static IMU recording")
    p.add_argument("bag")
    p.add_argument("--topic", default="/imu/data")
    p.add_argument("--out", help="folder for the plot and the config fragment")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier analysis in --out")

    p = sub.add_parser("replay", help="the live engine fed from a bag, no ROS needed")
    p.add_argument("bag")
    _add_config(p, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true", help="replace an earlier replay in --out")

    p = sub.add_parser("demo", help="simulate + process + evaluate on an embedded default")
    p.add_argument("--platform", choices=PLATFORMS, default="car")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--out", default="kls_demo")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in --out")
    p.add_argument("--control", action="store_true",
                   help="also process with control surfaces of the simulated scene (some held out as check "
                        "surfaces) and print the results without and with control side by side")
    p.add_argument("--seed", type=int, default=1, help="the simulation's seed")

    p = sub.add_parser("node", help="run a node without ROS, over a direct DDS transport")
    p.add_argument("which", choices=("fusion", "recorder"))
    p.add_argument("--transport", choices=("dds",), default="dds")
    _add_config(p)
    p.add_argument("--out", help="recorder output folder")

    p = sub.add_parser("play", help="publish a bag's topics on the wire")
    p.add_argument("bag")
    p.add_argument("--transport", choices=("dds",), default="dds")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (0 = as fast as possible)")
    p.add_argument("--start-delay", type=float, default=1.0, help="seconds for DDS discovery before the first message")
    p.add_argument("--clock", type=float, nargs="?", const=40.0, default=0.0, metavar="HZ",
                   help="publish /clock with the bag's time (default 40 Hz)")
    p.add_argument("--loop", type=int, nargs="?", const=0, default=1, metavar="N",
                   help="play N times (no N: until interrupted)")
    p.add_argument("--topics", nargs="+", help="play only these topics")
    p.add_argument("--remap", nargs="+", metavar="FROM:=TO", help="publish topic FROM as TO")

    p = sub.add_parser("repair", help="make an unfinished recording split readable")
    p.add_argument("bag")
    return parser


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    print(textwrap.fill(f"kls-fusion: warning: {message}", width=100, break_on_hyphens=False,
                        break_long_words=False), file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from kls_fusion.errors import EXIT_INTERRUPTED, KlsError

    try:
        with warnings.catch_warnings():
            if not args.debug:  # one line naming what is wrong, not the source line that warned
                warnings.showwarning = _show_warning
            module = importlib.import_module(f"kls_fusion.commands.{args.command}")
            return int(module.run(args) or 0)
    except KlsError as exc:
        if args.debug:
            raise
        print(textwrap.fill(f"kls-fusion {args.command}: error: {exc}", width=100, break_on_hyphens=False,
                            break_long_words=False), file=sys.stderr)  # paths stay whole
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"kls-fusion {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
