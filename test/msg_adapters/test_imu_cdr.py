"""msg_adapters.raw.imu_from_cdr: one serialized Imu, the live node's decoder, against the typestore."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.types import ImuSamples
from msg_adapters.imu import imu_to_msgs
from msg_adapters.raw import imu_from_cdr, imu_from_raw
from msg_adapters.typesys import jazzy_typestore


def _samples(n: int = 6) -> ImuSamples:
    rng = np.random.default_rng(3)
    t = 1_700_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 2_500_000
    return ImuSamples(t_ns=t, gyro=rng.normal(size=(n, 3)), accel=rng.normal(size=(n, 3)) + [0, 0, 9.8])


@pytest.mark.parametrize("frame_id", ["", "i", "imu", "imu_link", "a_longer_frame_name_17"])
@pytest.mark.parametrize("little", [True, False])
def test_imu_from_cdr_matches_the_typestore_and_the_batch_reader(frame_id: str, little: bool) -> None:
    s = _samples()
    ts = jazzy_typestore()
    raws = [ts.serialize_cdr(m, "sensor_msgs/msg/Imu", little_endian=little) for m in imu_to_msgs(s, frame_id=frame_id)]
    batch = imu_from_raw(raws)
    for k, raw in enumerate(raws):
        t_ns, gyro, accel = imu_from_cdr(raw)
        assert t_ns == s.t_ns[k] and np.array_equal(gyro, s.gyro[k]) and np.array_equal(accel, s.accel[k])
        assert t_ns == batch.t_ns[k] and np.array_equal(gyro, batch.gyro[k]) and np.array_equal(accel, batch.accel[k])


def test_imu_from_cdr_rejects_truncated_and_foreign_bytes() -> None:
    raw = jazzy_typestore().serialize_cdr(imu_to_msgs(_samples(1))[0], "sensor_msgs/msg/Imu")
    with pytest.raises(ValueError, match="does not fit an Imu"):
        imu_from_cdr(raw[:-16])
    with pytest.raises(ValueError, match="encapsulation"):
        imu_from_cdr(b"\x07" + raw[1:])
