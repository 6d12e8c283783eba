"""Topic profiles: which topic plays which role.

The HSR profile is the default (REFERENCE.md section 3). A user overrides roles
with a TOML file::

    name = "my-robot"
    [topics]
    hand_rgb = ["/camera/image_raw/compressed", "/camera/image_raw"]
    wrench = "/ft_sensor/wrench"

Each role lists candidate topics, first match wins, so one profile serves bags
recorded with raw or compressed images.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from slipviz.errors import RecordingError

#: What a role's messages carry: the reader, the replay and the viewer dispatch on this, never on role names.
ROLE_KINDS: dict[str, str] = {
    "head_rgb": "color",
    "head_depth": "depth",
    "hand_rgb": "color",
    "wrench": "wrench",
    "audio": "audio",
    "audio_info": "audio_info",
    "joint_states": "joints",
    "gripper_command": "gripper_command",
}
#: Roles a topic profile maps to topics.
ROLES: tuple[str, ...] = tuple(ROLE_KINDS)
IMAGE_ROLES: tuple[str, ...] = tuple(r for r, kind in ROLE_KINDS.items() if kind in ("color", "depth"))


def is_depth_role(role: str) -> bool:
    return ROLE_KINDS.get(role) == "depth"

HSR_TOPICS: dict[str, tuple[str, ...]] = {
    "head_rgb": (
        "/hsrb/head_rgbd_sensor/rgb/image_rect_color",
        "/hsrb/head_rgbd_sensor/rgb/image_rect_color/compressed",
    ),
    "head_depth": (
        "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw",
        "/hsrb/head_rgbd_sensor/depth_registered/image",
        "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw/compressedDepth",
    ),
    "hand_rgb": ("/hsrb/hand_camera/image_raw", "/hsrb/hand_camera/image_raw/compressed"),
    "wrench": ("/hsrb/wrist_wrench/raw", "/hsrb/wrist_wrench/compensated"),
    "audio": ("/audio/audio_stamped", "/audio/audio"),
    "audio_info": ("/audio/audio_info",),
    "joint_states": ("/hsrb/joint_states",),
    "gripper_command": ("/hsrb/gripper_controller/command",),
}

#: The HSR gripper joint, and the opening (rad) above which the hand counts as open.
GRIPPER_JOINT = "hand_motor_joint"


@dataclass(frozen=True)
class TopicProfile:
    name: str = "hsr"
    topics: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(HSR_TOPICS))
    gripper_joint: str = GRIPPER_JOINT

    def candidates(self, role: str) -> tuple[str, ...]:
        return self.topics.get(role, ())

    @classmethod
    def from_toml(cls, path: Path | str) -> "TopicProfile":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise RecordingError(path, "profile file not found", "give the path of a TOML topic profile") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise RecordingError(path, f"profile is not valid TOML ({exc})", "fix the file's syntax") from None
        topics = dict(HSR_TOPICS)
        for role, value in (data.get("topics") or {}).items():
            if role not in ROLES:
                raise RecordingError(
                    path, f"unknown role {role!r} in [topics]", f"use one of {', '.join(ROLES)}"
                )
            names = (value,) if isinstance(value, str) else tuple(value)
            if not names or not all(isinstance(n, str) and n.startswith("/") for n in names):
                raise RecordingError(path, f"role {role!r} needs topic names starting with '/'", "fix [topics]")
            topics[role] = names
        return cls(
            name=str(data.get("name", path.stem)),
            topics=topics,
            gripper_joint=str(data.get("gripper_joint", GRIPPER_JOINT)),
        )


HSR = TopicProfile()
