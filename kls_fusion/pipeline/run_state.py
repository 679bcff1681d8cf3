"""The state one ``process`` run shares between its driver, steps, writers and report."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kls_fusion.pipeline.step_records import STEPS

if TYPE_CHECKING:
    import numpy as np

    from kls_fusion.config import Config
    from kls_fusion.estimation.inertial.preprocess import GnssEpochs
    from kls_fusion.estimation.inertial.standstill import Standstill
    from kls_fusion.evaluation.holdout import HeldOut
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.io.sensor_data import SensorData
    from kls_fusion.pipeline.trajectories import StepTrajectory
    from kls_fusion.pipeline.workspace import Workspace
    from kls_fusion.types import ImuSamples


@dataclass(frozen=True, eq=False)
class Inputs:
    """The loaded, cleaned sensor data (step 1): data (the bag's IMU, GNSS, encoder data), imu
    (prepared samples), frame (the map frame), epochs (GNSS epochs in map, with the hold-out
    applied)."""

    data: SensorData
    imu: ImuSamples
    frame: LocalFrame
    epochs: GnssEpochs


@dataclass
class Run:
    """State shared by the steps of one ``process`` run.

    report: the report.json data as the steps fill it; trajectories: each finished step's
    trajectory by step name, in run order ("kalman", "gnss_imu", "joint", "joint.2", ...);
    holdout: the GNSS fixes kept out of the adjustment (``gnss.holdout_every``); cloud_sample:
    (xyz (n, 3), t_ns (n,)) about 0.1 % of the last cloud's points (the report's top view);
    peak_mb: the process's peak RSS after each step.
    """

    bag: Path
    cfg: Config
    ws: Workspace
    until: str
    log: Callable[[str], None]
    report: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    loaded: Inputs | None = None
    trajectories: dict[str, StepTrajectory] = field(default_factory=dict)
    holdout: HeldOut | None = None
    cloud_sample: tuple[np.ndarray, np.ndarray] | None = None
    peak_mb: dict[str, float] = field(default_factory=dict)
    standstill: Standstill | None = None  # the standstill intervals (pipeline.standstill.run_standstill), once detected

    def wants(self, step: str) -> bool:
        return STEPS.index(step) <= STEPS.index(self.until)

    def warn(self, text: str) -> None:
        self.warnings.append(text)
        self.log(f"warning: {text}")

    @property
    def inputs(self) -> Inputs:
        """The loaded data (RuntimeError before step 1 ran: a programming error, not a user's)."""
        if self.loaded is None:
            raise RuntimeError("the run's sensor data are read before they were loaded")
        return self.loaded

    @property
    def imu(self) -> ImuSamples:
        return self.inputs.imu

    @property
    def epochs(self) -> GnssEpochs:
        return self.inputs.epochs

    @property
    def frame(self) -> LocalFrame:
        return self.inputs.frame

    @property
    def data(self) -> SensorData:
        return self.inputs.data
