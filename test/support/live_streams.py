"""Feeding the live engine's calibrators sample by sample in stamp order (the live timing tests)."""
from __future__ import annotations

import numpy as np

from kls_fusion.live.imu_timing import ReversalCalibrator


def stream_arrays(cal: ReversalCalibrator, t_imu_ns: np.ndarray, gyro_z: np.ndarray, t_enc_ns: np.ndarray,
                  angle: np.ndarray) -> list:
    """Feed IMU gyro-z and encoder samples to ``cal`` in stamp order; the estimates it emits."""
    out = []
    i = j = 0
    while i < t_imu_ns.size or j < t_enc_ns.size:
        if j >= t_enc_ns.size or (i < t_imu_ns.size and t_imu_ns[i] <= t_enc_ns[j]):
            cal.add_imu(int(t_imu_ns[i]), float(gyro_z[i]))
            i += 1
        else:
            cal.add_encoder(int(t_enc_ns[j]), float(angle[j]))
            j += 1
        e = cal.poll()
        if e is not None:
            out.append(e)
    return out
