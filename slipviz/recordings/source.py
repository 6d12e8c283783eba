"""From a path to a Recording: which reader handles what, and expanding folders into trials."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

from slipviz.errors import RecordingError, SlipvizError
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


def no_recordings(paths: Iterable[Path | str], error: type[SlipvizError] = SlipvizError) -> SlipvizError:
    """The one line for paths that hold no recording (an empty folder, a folder of other files)."""
    return error(f"no recordings found under {', '.join(map(str, paths))}; give bags, ROS 2 bag folders or the "
                 "authors' trial folders")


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
    real: set[str] = set()
    for p in found:
        try:
            resolved = str(p.resolve()) if p.exists() else str(p)
        except (OSError, RuntimeError):  # a symlink loop as a path given by the user
            resolved = str(p)
        if resolved not in real:  # the same recording reached twice (a symlink to it) is opened once
            real.add(resolved)
            unique.append(p)
    return unique


#: folders deeper than this below a given folder are not searched (a real tree of trials is a few levels deep)
MAX_WALK_DEPTH = 16


def _walk(folder: Path, seen: set[tuple[int, int]] | None = None, depth: int = 0) -> list[Path]:
    """Recordings under `folder`; every real folder is visited once, so symlink loops cannot multiply the walk."""
    seen = set() if seen is None else seen
    try:
        st = folder.stat()
        children = sorted(folder.iterdir())
    except OSError:  # unreadable, or a symlink loop the OS refuses to resolve
        return []
    key = (st.st_dev, st.st_ino)
    if key in seen or depth > MAX_WALK_DEPTH:
        return []
    seen.add(key)
    out: list[Path] = []
    for child in children:
        if child.name.startswith("."):
            continue
        try:
            kind = kind_of(child)
            is_dir = child.is_dir()
        except OSError:
            continue
        if kind is not None:
            out.append(child)
        elif is_dir:
            out.extend(_walk(child, seen, depth + 1))
    return out
