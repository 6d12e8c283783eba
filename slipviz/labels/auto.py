"""Drop times proposed from recordings, compared with the stored labels.

Detection lives in the recordings layer (gripper command, hand joint, F/T
weight, the authors' CSV); this module only compares and, when asked, writes
the proposals as one undoable batch. A manual label is never overwritten
unless forced,
nor a drop from a more trusted source (DROP_SOURCES order).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from slipviz.labels.journal import Change
from slipviz.labels.record import LabelRecord
from slipviz.labels.store import LabelStore
from slipviz.errors import SlipvizError
from slipviz.recordings.types import DROP_SOURCES, TrialMeta

#: closer than this, a proposal agrees with the stored drop
SAME_TOLERANCE_S = 0.001

#: new/update write the drop; keep: the stored drop is manual or from a more trusted source
ACTIONS = ("new", "update", "same", "keep", "no-drop")


@dataclass(frozen=True)
class Proposal:
    meta: TrialMeta
    stored: LabelRecord | None
    action: str  # one of ACTIONS: what --apply does
    difference_s: float | None  # proposed minus stored drop, seconds; None when either is unknown

    @property
    def trial_id(self) -> str:
        return self.meta.trial_id

    @property
    def writes_drop(self) -> bool:
        return self.action in ("new", "update")


def propose(
    metas: Iterable[TrialMeta],
    stored: Mapping[str, LabelRecord],
    force: bool = False,
    tolerance_s: float = SAME_TOLERANCE_S,
) -> list[Proposal]:
    """One proposal per recording, in the order given."""
    out = []
    for meta in metas:
        record = stored.get(meta.trial_id)
        difference = None
        if meta.drop_ns is None or meta.drop_source not in DROP_SOURCES or meta.drop_source == "none":
            action = "no-drop"
        elif record is None or not record.has_drop:
            action = "new"
        else:
            stored_ns = record.resolved_drop_ns(meta.start_ns)
            if stored_ns is not None:
                difference = (meta.drop_ns - stored_ns) / 1e9
            trusted_more = DROP_SOURCES.index(record.source) < DROP_SOURCES.index(meta.drop_source)
            if difference is not None and abs(difference) <= tolerance_s and (
                    record.source == meta.drop_source or trusted_more):
                action = "same"
            elif (record.source == "manual" or trusted_more) and not force:
                action = "keep"
            else:
                action = "update"
        out.append(Proposal(meta=meta, stored=record, action=action, difference_s=difference))
    return out


def apply(store: LabelStore, proposals: Sequence[Proposal]) -> list[Change]:
    """Write the drops of new/update proposals and fill missing trial facts, as one batch."""
    changes: list[Change] = []
    with store.batch():
        for proposal in proposals:
            meta = proposal.meta
            change = None
            if proposal.writes_drop:
                change = store.set_drop(meta.trial_id, stamp_ns=meta.drop_ns, start_ns=meta.start_ns,
                                        source=meta.drop_source, meta=meta)
            elif proposal.stored is not None:
                # Keep the drop, but complete what the recording knows and the label lacks.
                record = proposal.stored
                change = store.set_meta(
                    meta.trial_id,
                    object=meta.object if record.object is None else None,
                    pattern=meta.pattern if record.pattern is None else None,
                    condition=meta.condition if record.condition is None else None,
                    start_ns=meta.start_ns if record.start_ns is None else None,
                    end_ns=meta.end_ns if record.end_ns is None and record.start_ns in (None, meta.start_ns) else None,
                )
            if change is not None:
                changes.append(change)
    return changes


def _open_meta(job: tuple) -> TrialMeta | str:
    """One recording's TrialMeta (a worker's task), or the one-line reason it cannot be opened."""
    from slipviz.recordings.source import open_recording

    path, profile = job
    try:
        recording = open_recording(path, profile) if profile is not None else open_recording(path)
    except SlipvizError as exc:
        return str(exc)
    close = getattr(recording, "close", None)
    if callable(close):
        close()
    return recording.meta


def open_metas(paths: Iterable[Path | str], profile=None, engine=None) -> tuple[list[TrialMeta], list[str]]:
    """TrialMeta of each recording (folders expand), opened by `engine`'s workers (default: here), in order;
    one that cannot be opened gives an error line and is skipped; paths that hold no recording are an error."""
    from slipviz.engine import SERIAL, run_tasks
    from slipviz.recordings.source import find_recordings, no_recordings

    found = find_recordings(paths)
    if not found:
        raise no_recordings(paths)
    opened = run_tasks(_open_meta, [(path, profile) for path in found], engine or SERIAL, min_items_per_worker=2)
    return [m for m in opened if not isinstance(m, str)], [m for m in opened if isinstance(m, str)]
