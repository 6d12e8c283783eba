"""The base IMU, an opt-in modality the paper does not use.

From sensor_msgs/Imu (HSR /hsrb/base_imu/data): linear acceleration [m/s^2]
and angular velocity [rad/s], six values a reading, min-max scaled by the
model and tiled over the 8x8 grid like the F/T scalar (6 x 8 x 8 inputs). The
base shakes when an object hits the floor beside it and when the robot brakes;
it is opt-in (only in datasets that name it) and sampled on the grid the
cameras, F/T and microphone define, so datasets and models without it are
exactly what they were. The message kind (decode, topic, viewer plot) is the
"imu" entry of recordings/messages.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from slipviz.features.modalities.spec import Branch, Modality, OnlineContext, OnlineStream, SampleStream, sample_payloads
from slipviz.recordings.types import Recording


def imu_row(values: Any) -> np.ndarray | None:
    """One decoded reading -> float32 (6,), or None when it is not six finite values (offline and online alike)."""
    row = np.asarray(values, np.float64).reshape(-1)
    return row.astype(np.float32) if row.size == 6 and np.all(np.isfinite(row)) else None


class Imu(Modality):
    name = "imu"
    role = "base_imu"
    display = "base IMU"
    unit = "m/s^2 | rad/s"
    entity = "/robot/base/imu"
    sensor_set = "imu"
    opt_in = True
    defines_grid = False

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (6,)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        return Branch(self.name, "tile", 6, 6)

    def present(self, recording: Recording) -> bool:
        return recording.has(self.role) and hasattr(recording, "payloads")

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        return sample_payloads(self.name, recording, self.role, imu_row, ticks_ns, tolerance_ns)

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        return SampleStream(self, context, tolerance_ns, imu_row, lambda sample: sample[None].astype(np.float32))


IMU = Imu()
