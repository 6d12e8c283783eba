"""Entity paths of a logged trial: a tree that reads like the robot.

The blueprint, the logger and the tests all name entities through these
constants, so a path is spelled in exactly one place.

Each modality's own entity comes from its spec in the modality table; the
paths below hang off those.
"""

from __future__ import annotations

from slipviz.features.modalities import MODALITIES, REGISTERED
from slipviz.recordings.messages import (  # noqa: F401  the scalar plots of the message table, spelled there
    FORCE,
    GRIPPER_COMMAND,
    GRIPPER_EFFORT,
    GRIPPER_POSITION,
    MIC_LEVEL,
    TORQUE,
    WEIGHT,
)
from slipviz.recordings.profile import IMAGE_ROLES

ROBOT = "/robot"
HEAD_RGB = MODALITIES["head_rgb"].entity
HEAD_DEPTH = MODALITIES["head_depth"].entity
HAND_CAMERA = MODALITIES["hand_rgb"].entity
#: image role -> the entity its frames are logged to
IMAGE_ENTITIES: dict[str, str] = {spec.role: spec.entity for spec in REGISTERED if spec.role in IMAGE_ROLES}
#: the cameras whose frames are depth (drawn with a colour map and its scale)
DEPTH_ROLES = frozenset(role for role in IMAGE_ENTITIES if role.endswith("depth"))

FT = MODALITIES["ft"].entity

GRIPPER = "/robot/hand/gripper"

MIC = MODALITIES["mic"].entity
AUDIO = "/robot/mic/audio"
MFCC = "/robot/mic/mfcc"
MFCC_AXES = "/robot/mic/mfcc/axes"  # labels drawn beside the image
MFCC_SCALE = "/robot/mic/mfcc/scale"  # its colour bar

TRIAL = "/trial"  # the trial's title card: id, object, pattern, condition, verdict
DETECTOR = "/detector"
LABELS = "/labels"
LABEL_STATE = "/labels/state"
LABEL_DROP = "/labels/drop"
EVENTS = "/events"

#: Timelines: the ROS clock, and seconds relative to the drop (trials line up on it).
ROS_TIME = "ros_time"
DROP_TIME = "drop_time"
#: Where drop_time puts the drop. Rerun draws no compressed frame (EncodedImage, EncodedDepthImage,
#: VideoStream: measured in the headless viewer, rerun-sdk 0.41.0 to 0.47.0, benchmarks/negative_time.py) at a
#: negative time of a duration timeline, and it has no setting to label a timeline from another origin; so
#: drop_time is seconds from the drop + 1000 (tests/test_viewer_headless.py fails once a Rerun needs it no
#: more), positive for every frame of a trial up to 1000 s before its drop (older frames are logged decoded). Reviews saved
#: before this have the drop at 0: `drop_time_offset_s` (viz.viewer) reads which.
DROP_TIME_OFFSET_S = 1000.0
DROP_TIME_OFFSET_NS = int(DROP_TIME_OFFSET_S * 1e9)
#: the recording property that says a file's offset (absent in reviews saved before it)
DROP_TIME_PROPERTY = "slipviz"
#: the recording property of a trial saved in a triage queue (`triage --save`): its rank, worst first, and why
TRIAGE_PROPERTY = "slipviz_triage"


def detector_entity(model: str, what: str) -> str:
    """/detector/<model>/<nap|threshold|alarm>; model names are made path-safe."""
    return f"{DETECTOR}/{safe_name(model)}/{what}"


def detector_member_entity(model: str, member: str) -> str:
    """/detector/<model>/members/<member>: a fused model's calibrated surprise of one member (which sensor fired)."""
    return detector_entity(model, f"members/{safe_name(member)}")


def safe_name(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
    return keep or "model"
