"""The steps of ``kls-fusion process`` (paper Fig. 4) as one table: name, title, the config
sections each result depends on and the files it writes.

:data:`STEPS` (the ``--until`` choices, in run order) is derived from :data:`STEP_RECORDS`.
This module imports nothing beyond the standard library: the CLI parser reads it.
"""
from __future__ import annotations

from dataclasses import dataclass

# what the final trajectory writes into OUT itself (steps 3 and 6: the run's last adjustment)
TRAJECTORY_OUTPUTS = ("trajectory.tum", "calibration.yaml", "trajectory.csv", "trajectory.sbet",
                      "trajectory_smrmsg.out", "trajectory_bag")


@dataclass(frozen=True)
class StepRecord:
    """One step of the workflow.

    name: the ``--until`` choice and the folder ``OUT/<name>/`` (``<name>.<k>`` for outer iteration
    k of a repeated step); paper_step: its number(s) in the paper's workflow; title: what it does;
    sections: the config sections its result depends on (beyond the steps before it);
    result_format: raised when the saved result gains content older results lack (those are
    recomputed, :meth:`~kls_fusion.pipeline.workspace.Workspace.fingerprint`); unused:
    ``"section.prefix"`` keys of those sections that only later steps read; saved: the step keeps
    its result in ``OUT/<name>/result.pkl`` with a ``done.json`` stamp (reused by ``--resume``);
    step_files: the files it writes into its folder besides those; out_files: the files it writes
    into OUT itself; repeated: run again per outer iteration (``solver.outer_iterations``).
    """

    name: str
    paper_step: str
    title: str
    sections: tuple[str, ...]
    result_format: int = 1
    unused: tuple[str, ...] = ()
    saved: bool = True
    step_files: tuple[str, ...] = ()
    out_files: tuple[str, ...] = ()
    repeated: bool = False


STEP_RECORDS: tuple[StepRecord, ...] = (
    StepRecord("kalman", "2", "Kalman filter and RTS smoother: the initial trajectory",
               ("topics", "frame", "extrinsics", "imu", "gnss"), step_files=("trajectory.tum",)),
    StepRecord("gnss_imu", "3", "GNSS/IMU adjustment", ("extrinsics", "imu", "gnss", "solver"),
               step_files=("trajectory.tum", "calibration.yaml"), out_files=TRAJECTORY_OUTPUTS),
    StepRecord("georeference", "4", "the points through the GNSS/IMU trajectory", ("lidar",), saved=False,
               out_files=("cloud_gnss_imu.laz",)),
    # format 2: with the extraction trajectory rotation
    StepRecord("features", "4-5", "georeferenced segments and their plane features", ("lidar",), result_format=2,
               unused=("lidar.matching", "lidar.adjustment"), repeated=True),
    StepRecord("joint", "6", "GNSS/IMU/LiDAR adjustment", ("lidar", "solver", "extrinsics", "control"),
               step_files=("trajectory.tum", "calibration.yaml"), out_files=TRAJECTORY_OUTPUTS, repeated=True),
    StepRecord("cloud", "7", "the final cloud", ("lidar", "frame", "solver"), saved=False, out_files=("cloud.laz",)),
)

STEPS: tuple[str, ...] = tuple(r.name for r in STEP_RECORDS)
_BY_NAME = {r.name: r for r in STEP_RECORDS}


def step_record(step: str) -> StepRecord:
    """The record of ``step``: a name of :data:`STEPS` or ``<name>.<k>`` (outer iteration k of a
    repeated step); KeyError for anything else."""
    name, dot, k = step.partition(".")
    record = _BY_NAME.get(name)
    if record is None or (dot and not (record.repeated and k.isdigit())):
        raise KeyError(f"no step {step!r} (steps: {', '.join(STEPS)})")
    return record
