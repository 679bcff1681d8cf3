"""kls_fusion: holistic GNSS/IMU/LiDAR trajectory and calibration for kinematic laser scanning."""
from __future__ import annotations

__version__ = "0.1.0"
