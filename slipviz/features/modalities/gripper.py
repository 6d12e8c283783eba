"""The gripper's own state, a modality the paper does not use.

From /hsrb/joint_states: the gripper joint's position [rad] (how far the hand
is open) and effort [N m] (how hard it squeezes; it falls when the object
slips out). Min-max scaled by the model, tiled over the 8x8 grid like the F/T
scalar (2 x 8 x 8 = 128 inputs). Opt-in (only in datasets that name it) and
sampled on the grid the cameras, F/T and microphone define, so datasets and
models without it are exactly what they were.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from slipviz.features.modalities.spec import Branch, Modality, OnlineContext, OnlineStream, SampleStream, sample_on_grid
from slipviz.recordings.profile import GRIPPER_JOINT
from slipviz.recordings.types import Recording


def gripper_state(position: np.ndarray, effort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, effort) columns -> float32 (n, 2) rows and which are usable (offline and online alike).

    A reading without a position is unusable; a missing effort counts as 0.
    """
    position = np.asarray(position, np.float64).reshape(-1)
    effort = np.asarray(effort, np.float64).reshape(-1)
    valid = np.isfinite(position)
    values = np.stack([position, np.where(np.isfinite(effort), effort, 0.0)], axis=1)
    return values.astype(np.float32), valid


class Gripper(Modality):
    name = "gripper"
    role = "joint_states"
    display = "gripper"
    unit = "rad | N m"
    entity = "/robot/hand/gripper"
    sensor_set = "gripper"
    opt_in = True
    defines_grid = False
    # never a learned input: the generated trials drop by opening the gripper, so its joint state carries the
    # label itself and a scorer trained on it would learn the generator's script, not a slip
    window = None

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (2,)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        return Branch(self.name, "tile", 2, 2)

    @staticmethod
    def joint(profile: Any) -> str:
        return getattr(profile, "gripper_joint", None) or GRIPPER_JOINT

    def present(self, recording: Recording) -> bool:
        return recording.has(self.role) and self.joint(getattr(recording, "profile", None)) in recording.joints().names

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        joints = recording.joints()
        values, valid = gripper_state(*joints.joint(self.joint(getattr(recording, "profile", None))))
        if not valid.any():
            return None
        on_grid, stale = sample_on_grid(values[valid], joints.stamps_ns[valid], ticks_ns, tolerance_ns)
        return {self.name: on_grid.astype(np.float32)}, stale

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        joint = self.joint(context.profile)

        def encode(reading: Any) -> np.ndarray | None:
            names = tuple(getattr(reading, "names", ()))
            if joint not in names:
                return None
            j = names.index(joint)
            values, valid = gripper_state(np.asarray(reading.position)[j : j + 1], np.asarray(reading.effort)[j : j + 1])
            return values[0] if valid[0] else None

        return SampleStream(self, context, tolerance_ns, encode, lambda sample: sample[None].astype(np.float32))


GRIPPER = Gripper()
