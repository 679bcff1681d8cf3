"""Step 6 with and without the robust losses' radial curvature (Newton vs IRLS steps while LM
reuses its factor), from the same step-3 and feature results.

    .venv/bin/python bench/bench_robust_curvature.py --data DIR --run RUN --work WORK

DIR: a folder written by ``kls-fusion simulate`` (bag, config.yaml, truth); RUN: a finished
``kls-fusion process`` output folder of that bag.  For each variant RUN is copied to
``WORK/<variant>`` without its step-6 and cloud results and ``kls-fusion process --resume --until
joint`` runs there in a child process (the earlier steps are reused).  Prints per variant the CPU
seconds of the child (user + system: on a shared machine the wall time is inflated by the other
load, the CPU time much less), its wall time, the iterations of the final LM solve, its final cost,
and the step-6 trajectory's position 3D / heading RMSE against truth/trajectory.tum.
"""
from __future__ import annotations

import argparse
import json
import pickle
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_CHILD = """
import dataclasses, runpy, sys
from kls_fusion.estimation.solver import lm
if sys.argv[1] == "irls":
    @dataclasses.dataclass(frozen=True)
    class _Irls(lm.LmOptions):
        robust_curvature: bool = False
    lm.LmOptions = _Irls
sys.argv = ["kls_fusion", *sys.argv[2:]]
runpy.run_module("kls_fusion", run_name="__main__")
"""


def _copy_run(run: Path, dst: Path) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in run.iterdir():
        if f.name in ("joint", "cloud.laz", "evaluation", ".kls_fusion.lock"):
            continue
        (shutil.copytree if f.is_dir() else shutil.copy2)(f, dst / f.name)


def _errors(folder: Path, truth_tum: Path) -> dict[str, float]:
    from kls_fusion.evaluation.trajectory_errors import trajectory_errors
    from kls_fusion.io.tum import read_tum

    res = pickle.loads((folder / "joint" / "result.pkl").read_bytes())
    lo, hi = res.time_range_ns()
    t = np.arange(lo + int(0.5e9), hi - int(0.5e9), int(1e9 / 50), dtype=np.int64)
    s = trajectory_errors(res.poses(t), read_tum(truth_tum)).summary()
    return {"position_3d_rmse_mm": s["position_3d"]["rmse"] * 1e3, "heading_rmse_deg": s["heading_deg"]["rmse"]}


def run_variant(variant: str, data: Path, run: Path, work: Path) -> dict[str, Any]:
    folder = work / variant
    _copy_run(run, folder)
    cmd = [sys.executable, "-c", _CHILD, variant, "process", str(data / "bag"), "--config", str(data / "config.yaml"),
           "--out", str(folder), "--accept-quality", "--resume", "--until", "joint"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    report = json.loads((folder / "report.json").read_text())
    conv = report.get("joint", {}).get("convergence", {})
    final = conv.get("before_variance_components", conv)  # the final solve (a re-solve may follow it)
    return {"variant": variant, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "wall_s": wall, "final_iterations": final.get("iterations"), "final_cost": final.get("final_cost"),
            **_errors(folder, data / "truth" / "trajectory.tum")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--run", required=True, type=Path)
    ap.add_argument("--work", required=True, type=Path)
    ap.add_argument("--variants", nargs="+", default=["irls", "newton"], choices=["irls", "newton"])
    args = ap.parse_args()
    rows = [run_variant(v, args.data, args.run, args.work) for v in args.variants]
    print(f"{'variant':<8} {'CPU s':>7} {'wall s':>7} {'final LM it.':>12} {'final cost':>11} "
          f"{'pos. RMSE mm':>12} {'heading RMSE deg':>16}")
    for r in rows:
        print(f"{r['variant']:<8} {r['cpu_s']:7.1f} {r['wall_s']:7.1f} {r['final_iterations']!s:>12} "
              f"{r['final_cost']:11.1f} {r['position_3d_rmse_mm']:12.2f} {r['heading_rmse_deg']:16.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
