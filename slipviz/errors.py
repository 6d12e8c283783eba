"""The root error and the warnings of slipviz, on the ground floor: every layer imports them from here.

Every message is one line naming the file, the topic (when there is one), what
is wrong and what to do, so the CLI can print it as it is.
"""

from __future__ import annotations

import warnings
from pathlib import Path


class SlipvizError(Exception):
    """Base of every error slipviz reports to a user as one line."""


class RecordingError(SlipvizError):
    """A recording cannot be used at all (nothing usable remains)."""

    def __init__(self, path: Path | str, problem: str, fix: str, topic: str | None = None):
        self.path = Path(path)
        self.topic = topic
        self.problem = problem
        self.fix = fix
        super().__init__(format_problem(path, problem, fix, topic))


class DecodeError(SlipvizError):
    """One message cannot be decoded (wrong size, bad encoding, corrupt payload)."""


class RecordingWarning(UserWarning):
    """Part of a recording was skipped; the rest is usable."""


def format_problem(path: Path | str, problem: str, fix: str, topic: str | None = None) -> str:
    where = f"{path}" + (f" [{topic}]" if topic else "")
    return f"{where}: {problem}; {fix}"


def warn(path: Path | str, problem: str, fix: str, topic: str | None = None) -> str:
    """Emit a RecordingWarning and return its text (callers also keep it in lists)."""
    text = format_problem(path, problem, fix, topic)
    warnings.warn(text, RecordingWarning, stacklevel=2)
    return text
