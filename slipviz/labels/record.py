"""One trial's label as stored: the drop time, exclusion and what the trial was."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from slipviz.labels.errors import RECOVER_FIX, LabelError
from slipviz.recordings.types import DROP_SOURCES, TrialLabel, stamp_at

#: Fields that say who changed a record and when; not part of what the label *is*.
STAMP_FIELDS = ("who", "when")
#: ROS stamps in ns are int64 everywhere they go (numpy, Rerun, sqlite): a label outside breaks every later use
INT64_MAX = 2**63 - 1
#: a drop this many seconds after the start is no drop in a trial (about 116 days)
MAX_DROP_S = 1e7


@dataclass(frozen=True)
class LabelRecord:
    trial_id: str
    drop_s: float | None = None  # seconds from the recording start
    drop_ns: int | None = None  # ROS stamp of the drop
    start_ns: int | None = None  # ROS stamp of the recording start (converts the two above)
    end_ns: int | None = None  # ROS stamp of the recording end, learnt with the start: a drop past it is refused
    source: str = "none"  # where the drop time came from, one of DROP_SOURCES
    excluded: bool = False
    reason: str = ""
    object: str | None = None
    pattern: str | None = None
    condition: str | None = None
    note: str = ""
    who: str = ""
    when: str = ""  # UTC ISO time of the last change

    @property
    def has_drop(self) -> bool:
        return self.drop_s is not None or self.drop_ns is not None

    def resolved_drop_ns(self, start_ns: int | None = None) -> int | None:
        """The drop stamp, computed from drop_s when only seconds are known and a start is."""
        if self.drop_ns is not None:
            return self.drop_ns
        start = self.start_ns if self.start_ns is not None else start_ns
        if self.drop_s is None or start is None:
            return None
        return stamp_at(start, self.drop_s)

    def same_label(self, other: LabelRecord | None) -> bool:
        """Equal apart from who changed it and when."""
        if other is None:
            return False
        return replace(self, who="", when="") == replace(other, who="", when="")

    def to_label(self, start_ns: int | None = None) -> TrialLabel:
        return TrialLabel(
            trial_id=self.trial_id,
            drop_ns=self.resolved_drop_ns(start_ns),
            drop_s=self.drop_s,
            excluded=self.excluded,
            reason=self.reason,
            source=self.source,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain values for TOML / JSON; None and empty notes are left out to keep files tidy."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if key == "trial_id" or value is None:
                continue
            if value == "" and key not in ("source", "who", "when"):
                continue
            out[key] = value
        return out

    @classmethod
    def from_dict(cls, trial_id: str, data: Any, path: Path | str) -> LabelRecord:
        """Validate a stored table; anything unexpected is a LabelError naming the trial."""

        def bad(problem: str) -> LabelError:
            return LabelError(path, f"trial {trial_id!r}: {problem}", RECOVER_FIX + " or fix the entry by hand")

        if not isinstance(data, dict):
            raise bad("is not a table")
        known = {f.name for f in fields(cls)} - {"trial_id"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise bad(f"unknown keys {unknown}")
        kinds: dict[str, tuple[type, ...]] = {
            "drop_s": (float, int),
            "drop_ns": (int,),
            "start_ns": (int,),
            "end_ns": (int,),
            "excluded": (bool,),
        }
        values: dict[str, Any] = {}
        for key, value in data.items():
            want = kinds.get(key, (str,))
            if isinstance(value, bool) and bool not in want:
                raise bad(f"{key} must be {want[0].__name__}, not bool")
            if not isinstance(value, want):
                raise bad(f"{key} must be {want[0].__name__}, not {type(value).__name__}")
            values[key] = float(value) if key == "drop_s" else value
        if "drop_s" in values and not (math.isfinite(values["drop_s"]) and 0 <= values["drop_s"] <= MAX_DROP_S):
            raise bad(f"drop_s {values['drop_s']:.6g} is not a time within a recording")
        for key in ("drop_ns", "start_ns", "end_ns"):
            if key in values and not 0 <= values[key] <= INT64_MAX:
                raise bad(f"{key} {str(values[key])[:40]} is outside the int64 range of ROS stamps")
        if values.get("end_ns", INT64_MAX) < values.get("start_ns", 0):
            raise bad(f"end_ns {values['end_ns']} is before start_ns {values.get('start_ns')}")
        if values.get("source", "none") not in DROP_SOURCES:
            raise bad(f"source {values['source']!r} is not one of {', '.join(DROP_SOURCES)}")
        return cls(trial_id=trial_id, **values)
