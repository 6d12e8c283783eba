"""Topic profiles: which topic plays which role.

The HSR profile is the default (REFERENCE.md section 3). A user overrides roles
with a TOML file::

    name = "my-robot"
    [topics]
    hand_rgb = ["/camera/image_raw/compressed", "/camera/image_raw"]
    wrench = "/ft_sensor/wrench"

Each role lists candidate topics, first match wins, so one profile serves bags
recorded with raw or compressed images. Relative names (``chatter``) match the
topic with or without its leading slash, as bags store either.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from slipviz.errors import RecordingError
from slipviz.recordings.messages import GRIPPER_JOINT, HSR_TOPICS, KINDS, ROLE_KINDS  # noqa: F401  (re-exported)

#: Roles a topic profile maps to topics: every role of the message table (recordings/messages.py).
ROLES: tuple[str, ...] = tuple(ROLE_KINDS)
IMAGE_ROLES: tuple[str, ...] = tuple(r for r, kind in ROLE_KINDS.items() if KINDS[kind].image)


def is_depth_role(role: str) -> bool:
    return role in ROLE_KINDS and KINDS[ROLE_KINDS[role]].depth


@dataclass(frozen=True)
class TopicProfile:
    name: str = "hsr"
    topics: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(HSR_TOPICS))
    gripper_joint: str = GRIPPER_JOINT

    def candidates(self, role: str) -> tuple[str, ...]:
        return self.topics.get(role, ())

    def resolve(self, role: str, available) -> list[str]:
        """Candidate topics of a role as they are named in a bag: `chatter` and `/chatter` are one topic."""
        out = []
        for name in self.candidates(role):
            for form in (name, "/" + name if not name.startswith("/") else name[1:]):
                if form in available and form not in out:
                    out.append(form)
                    break
        return out

    @classmethod
    def from_toml(cls, path: Path | str) -> "TopicProfile":
        path = Path(path)
        if not path.exists():
            raise RecordingError(path, "profile file not found", "give the path of a TOML topic profile")
        if not path.is_file():
            kind = "a directory" if path.is_dir() else "not a regular file"
            raise RecordingError(path, f"profile path is {kind}", "give the path of a TOML topic profile file")
        try:
            with open(path, "rb") as fh:
                raw = fh.read(MAX_PROFILE_BYTES + 1)
        except OSError as exc:
            raise RecordingError(path, f"profile cannot be read ({exc.strerror or exc})", "check the file's permissions") from None
        if len(raw) > MAX_PROFILE_BYTES:
            raise RecordingError(path, f"profile is larger than {MAX_PROFILE_BYTES // 1024} KiB", "give a TOML topic profile (a few lines)")
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise RecordingError(path, f"profile is not valid TOML ({str(exc)[:120]})", "fix the file's syntax") from None
        topics = dict(HSR_TOPICS)
        table = data.get("topics", {})
        if not isinstance(table, dict):
            raise RecordingError(
                path, f"'topics' is {_kind(table)}, not a table",
                "write [topics] with one line per role, e.g. wrench = \"/ft_sensor/wrench\"",
            )
        for role, value in table.items():
            if role not in ROLES:
                raise RecordingError(
                    path, f"unknown role {role[:40]!r} in [topics]", f"use one of {', '.join(ROLES)}"
                )
            names = (value,) if isinstance(value, str) else tuple(value) if isinstance(value, list) else None
            if not names or not all(isinstance(n, str) and n.strip("/ ") and len(n) <= 512 and n.isprintable() for n in names):
                raise RecordingError(
                    path, f"role {role!r} needs a topic name or a list of them (got {_kind(value)})",
                    f"write e.g. {role} = \"/my/topic\" or {role} = [\"/a\", \"/b\"] in [topics]",
                )
            topics[role] = names
        for key in ("name", "gripper_joint"):
            if key in data and not isinstance(data[key], str):
                raise RecordingError(path, f"{key!r} is {_kind(data[key])}, not a string", f"write {key} = \"...\"")
        return cls(
            name=str(data.get("name", path.stem)),
            topics=topics,
            gripper_joint=str(data.get("gripper_joint", GRIPPER_JOINT)),
        )


#: a topic profile is a few lines; anything larger (or endless, like /dev/zero) is no profile
MAX_PROFILE_BYTES = 256 * 1024


def _kind(value) -> str:
    if isinstance(value, list):
        return "a list of " + ", ".join(sorted({type(v).__name__ for v in value})) if value else "an empty list"
    name = type(value).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


HSR = TopicProfile()
