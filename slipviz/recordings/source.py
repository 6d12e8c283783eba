"""From a path to a Recording: which reader handles what, and expanding folders into trials."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

from slipviz.errors import RecordingError
from slipviz.recordings.profile import HSR, TopicProfile
from slipviz.recordings.types import Recording

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_ros2_bag_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def is_authors_trial(path: Path) -> bool:
    return path.is_dir() and ((path / "data" / "hand.csv").is_file() or (path.name == "data" and (path / "hand.csv").is_file()))


def kind_of(path: Path) -> str | None:
    """'bag', 'authors' or None when the path is no recording by itself."""
    if path.is_file() and path.suffix in BAG_SUFFIXES:
        return "bag"
    if is_ros2_bag_dir(path):
        return "bag"
    if is_authors_trial(path):
        return "authors"
    return None


def open_recording(path: Path | str | Sequence[Path | str], profile: TopicProfile = HSR) -> Recording:
    """The right Recording for a bag file, split .bag parts, a ROS 2 bag folder or an authors' trial folder."""
    if not isinstance(path, (str, Path)):
        paths = [Path(p) for p in path]
        if len(paths) != 1:
            from slipviz.recordings.bag import BagRecording

            return BagRecording(paths, profile)  # split ROS 1 bags
        path = paths[0]
    path = Path(path)
    if not path.exists():
        raise RecordingError(path, "path does not exist", "check the path")
    kind = kind_of(path)
    if kind == "bag":
        from slipviz.recordings.bag import BagRecording

        return BagRecording(path, profile)
    if kind == "authors":
        from slipviz.recordings.authors import AuthorsTrialFolder

        return AuthorsTrialFolder(path)
    if path.is_dir():
        raise RecordingError(
            path,
            "folder is neither a ROS 2 bag (metadata.yaml) nor an authors' trial (data/hand.csv)",
            "pass a bag or trial inside it, or use find_recordings to expand the folder",
        )
    raise RecordingError(path, f"unknown recording type {path.suffix or '(no suffix)'!r}", "pass a .bag, .mcap or .db3 file, a ROS 2 bag folder or an authors' trial folder")


def find_recordings(paths: Iterable[Path | str]) -> list[Path]:
    """Expand folders into the recordings inside them (a ROS 2 bag folder counts as one).

    Paths that are recordings themselves, or do not exist, are passed through so the
    caller's open reports them. Results keep the given order; folders expand sorted.
    """
    found: list[Path] = []
    for given in paths:
        path = Path(given)
        if not path.exists() or kind_of(path) is not None or not path.is_dir():
            found.append(path)
            continue
        found.extend(_walk(path))
    unique: list[Path] = []
    for p in found:
        if p not in unique:
            unique.append(p)
    return unique


def _walk(folder: Path) -> list[Path]:
    out: list[Path] = []
    for child in sorted(folder.iterdir()):
        if child.name.startswith("."):
            continue
        kind = kind_of(child)
        if kind is not None:
            out.append(child)
        elif child.is_dir():
            out.extend(_walk(child))
    return out
