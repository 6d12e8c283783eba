"""The base laser scan, an opt-in modality the paper does not use.

From sensor_msgs/LaserScan (HSR /hsrb/base_scan, 963 beams; the authors'
follow-up work fed its ranges to the same detector): the nearest range in
each of 24 equal sectors of the scan [m], a beam that saw nothing counting as
`FAR_M`. Fixed sectors make rows of one width whatever the scanner's beam
count. Min-max scaled by the model, compressed by a 1-D conv branch like the
MFCCs (2 x 8 x 8 inputs). Opt-in, and sampled on the grid the cameras, F/T and
microphone define. The message kind (decode, topic, viewer plot) is the
"laser_scan" entry of recordings/messages.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from slipviz.features.modalities.spec import Branch, Modality, OnlineContext, OnlineStream, SampleStream, sample_payloads
from slipviz.recordings.types import Recording

SECTORS = 24  # a width the 1-D conv branch (the MFCCs') ends in exactly one step for (9-26)
FAR_M = 10.0  # what a sector where no beam saw anything counts as (beyond a room)


def scan_sectors(ranges: Any) -> np.ndarray | None:
    """One scan's ranges -> float32 (SECTORS,) nearest range per sector, or None for fewer beams than sectors."""
    ranges = np.asarray(ranges, np.float32).reshape(-1)
    if ranges.size < SECTORS:
        return None
    seen = np.where(np.isfinite(ranges), np.minimum(ranges, FAR_M), FAR_M)
    edges = np.linspace(0, ranges.size, SECTORS + 1).astype(np.int64)
    return np.minimum.reduceat(seen, edges[:-1]).astype(np.float32)


class Laser(Modality):
    name = "laser"
    role = "base_scan"
    display = "base laser scan"
    unit = "m"
    entity = "/robot/base/scan"
    sensor_set = "laser"
    opt_in = True
    defines_grid = False

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (SECTORS,)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        return Branch(self.name, "conv1d", SECTORS, 2)

    def present(self, recording: Recording) -> bool:
        return recording.has(self.role) and hasattr(recording, "payloads")

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        return sample_payloads(self.name, recording, self.role, scan_sectors, ticks_ns, tolerance_ns)

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        return SampleStream(self, context, tolerance_ns, scan_sectors, lambda sample: sample[None].astype(np.float32))


LASER = Laser()
