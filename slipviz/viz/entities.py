"""Entity paths of a logged trial: a tree that reads like the robot.

The blueprint, the logger and the tests all name entities through these
constants, so a path is spelled in exactly one place.
"""

from __future__ import annotations

ROBOT = "/robot"
HEAD_RGB = "/robot/head/rgb"
HEAD_DEPTH = "/robot/head/depth"
HAND_CAMERA = "/robot/hand/camera"
IMAGE_ENTITIES: dict[str, str] = {"head_rgb": HEAD_RGB, "head_depth": HEAD_DEPTH, "hand_rgb": HAND_CAMERA}

FT = "/robot/wrist/ft"
FORCE = "/robot/wrist/ft/force"
TORQUE = "/robot/wrist/ft/torque"
WEIGHT = "/robot/wrist/ft/weight"

GRIPPER = "/robot/hand/gripper"
GRIPPER_POSITION = "/robot/hand/gripper/position"
GRIPPER_EFFORT = "/robot/hand/gripper/effort"
GRIPPER_COMMAND = "/robot/hand/gripper/command"

MIC = "/robot/mic"
AUDIO = "/robot/mic/audio"
MFCC = "/robot/mic/mfcc"
MIC_LEVEL = "/robot/mic/level"

DETECTOR = "/detector"
LABELS = "/labels"
LABEL_STATE = "/labels/state"
LABEL_DROP = "/labels/drop"
EVENTS = "/events"

#: Timelines: the ROS clock, and seconds relative to the drop (trials line up on it).
ROS_TIME = "ros_time"
DROP_TIME = "drop_time"


def detector_entity(model: str, what: str) -> str:
    """/detector/<model>/<nap|threshold|alarm>; model names are made path-safe."""
    return f"{DETECTOR}/{safe_name(model)}/{what}"


def safe_name(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
    return keep or "model"
