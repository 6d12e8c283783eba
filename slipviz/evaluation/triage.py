"""The worst trials first: which trials of a dataset an engineer should look at, and why.

Each trial of a scored dataset gets its findings, each with a weight; trials are ranked by the sum:

- ``missed``: the trial has a drop and the model's stored alarm policy raised no alarm in the slip window;
- ``false_alarm``: alarm onsets of the stored policy before the drop (or in a trial without one);
- ``label_far``: the drop the dataset uses is far from the one detected from the recording (gripper command,
  hand joint, F/T weight: ``label auto``), or one of them has no drop; needs the recordings;
- ``missing`` / ``stale``: a sensor never fresh in the trial, or stale (no message for 150 ms) on many ticks;
- ``disagree``: in a fused model, one member's surprise says slip where another's says normal.

The alarms are the model's stored policy (k of n over its level), the ones the robot raises, never the plain
threshold. A ranked queue is written as JSON; `label review --queue` walks it, `triage --save` logs it for the viewer.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from slipviz.errors import SlipvizError
from slipviz.evaluation.policy import WINDOW_S, Episodes
from slipviz.evaluation.scores import trial_runs
from slipviz.features.dataset import FeatureTable

#: the weight of each kind of finding (the rank is their sum): a missed drop outranks everything else
WEIGHTS = {"missed": 100.0, "false_alarm": 40.0, "missing": 60.0, "label_far": 30.0, "stale": 30.0, "disagree": 20.0}
#: each false alarm after the first adds this much, up to FALSE_ALARM_CAP in all
FALSE_ALARM_STEP, FALSE_ALARM_CAP = 10.0, 80.0
#: a label this far (s) from the drop detected in the recording is worth a look (the features tick at 10 Hz)
LABEL_FAR_S = 0.3
#: a sensor stale on at least this share of a trial's ticks is a finding (weighted by the share)
STALE_SHARE = 0.2
#: members disagree when one's peak surprise (-log tail probability) passes HIGH while another's stays under LOW
#: (p < 0.01 against p > 0.5 of normal operation)
DISAGREE_HIGH, DISAGREE_LOW = 4.6, 0.7
#: the queue file's format
QUEUE_VERSION = 1


class TriageError(SlipvizError):
    pass


@dataclass(frozen=True)
class Finding:
    kind: str  # a key of WEIGHTS
    weight: float
    text: str  # what an engineer reads, e.g. "missed the drop"


@dataclass
class TrialTriage:
    trial_id: str
    object: str
    condition: str
    split: str  # train / validation / test of the model, "unknown" when the dataset is not its own
    has_drop: bool
    detected: bool
    delay_s: float | None  # first alarm after the drop (None when missed or no drop)
    false_alarms: int
    label_offset_s: float | None  # the dataset's drop minus the detected one (None when not compared)
    stale: dict[str, float]  # modality -> share of ticks stale
    findings: list[Finding] = field(default_factory=list)
    path: str | None = None  # its recording, when the recordings were given

    @property
    def score(self) -> float:
        return float(sum(f.weight for f in self.findings))

    @property
    def why(self) -> str:
        return "; ".join(f.text for f in sorted(self.findings, key=lambda f: -f.weight)) or "nothing found"

    def as_dict(self) -> dict:
        out = asdict(self)
        out["score"] = self.score
        out["why"] = self.why
        return out


def _trial_split(splits: np.ndarray) -> str:
    for name in ("train", "validation", "test"):
        if (splits == name).any():
            return name
    return str(splits[0]) if len(splits) else "unknown"


def _drop_ns(stamps: np.ndarray, t_drop_s: np.ndarray) -> int | None:
    """The drop a trial's rows are timed from (None when it has none)."""
    known = np.flatnonzero(np.isfinite(t_drop_s))
    if not len(known):
        return None
    i = known[0]
    return int(stamps[i] - round(float(t_drop_s[i]) * 1e9))


def _events(findings: list[Finding], policy_alarm: np.ndarray, t_drop_s: np.ndarray, tick_s: float) -> tuple:
    counts = Episodes(np.zeros(len(t_drop_s), np.int8), t_drop_s, WINDOW_S, tick_s).count(policy_alarm)
    has_drop, detected = counts.drops > 0, counts.detected > 0
    if has_drop and not detected:
        findings.append(Finding("missed", WEIGHTS["missed"], f"missed the drop (no alarm within {WINDOW_S:.1f} s)"))
    if counts.false_alarms:
        n = counts.false_alarms
        weight = min(WEIGHTS["false_alarm"] + FALSE_ALARM_STEP * (n - 1), FALSE_ALARM_CAP)
        where = "before the drop" if has_drop else "in a trial without a drop"
        findings.append(Finding("false_alarm", weight, f"{n} false alarm{'s' * (n > 1)} {where}"))
    return has_drop, detected, (counts.delays_s[0] if counts.delays_s else None), counts.false_alarms


def _sensors(findings: list[Finding], stale: np.ndarray, modalities: Sequence[str]) -> dict[str, float]:
    shares = {m: float(stale[:, j].mean()) if len(stale) else 0.0 for j, m in enumerate(modalities)}
    for m, share in shares.items():
        if share >= 1.0:
            findings.append(Finding("missing", WEIGHTS["missing"], f"{m} never fresh (missing)"))
        elif share >= STALE_SHARE:
            findings.append(Finding("stale", WEIGHTS["stale"] * share, f"{m} stale on {share:.0%} of ticks"))
    return shares


def _label(findings: list[Finding], drop_ns: int | None, detected) -> float | None:
    """Compare the dataset's drop with the one detected from the recording (`detected`: (drop_ns, source))."""
    if detected is None:
        return None
    auto_ns, source = detected
    if drop_ns is None and auto_ns is None:
        return None
    if drop_ns is None or auto_ns is None:
        text = (f"the recording shows a drop ({source}) the dataset does not use" if drop_ns is None
                else "no drop detected in the recording, but the dataset has one")
        findings.append(Finding("label_far", WEIGHTS["label_far"], text))
        return None
    offset = (drop_ns - auto_ns) / 1e9
    if abs(offset) >= LABEL_FAR_S:
        weight = WEIGHTS["label_far"] * min(1.0 + abs(offset), 2.0)
        findings.append(Finding("label_far", weight, f"label {offset:+.2f} s from the drop detected by {source}"))
    return offset


def _disagreement(findings: list[Finding], surprises: Mapping[str, np.ndarray], t_drop_s: np.ndarray) -> None:
    if len(surprises) < 2:
        return
    window = np.isfinite(t_drop_s) & (t_drop_s >= -1e-9) & (t_drop_s <= WINDOW_S + 1e-9)
    rows = window if window.any() else np.ones(len(t_drop_s), bool)  # at the drop, else the whole trial
    peaks = {m: float(np.nanmax(np.where(np.isfinite(v[rows]), v[rows], np.nan), initial=0.0)) for m, v in surprises.items()}
    high = max(peaks, key=peaks.get)
    low = min(peaks, key=peaks.get)
    if peaks[high] >= DISAGREE_HIGH and peaks[low] <= DISAGREE_LOW:
        where = "at the drop" if window.any() else "in the trial"
        findings.append(Finding("disagree", WEIGHTS["disagree"],
                                f"members disagree {where}: {high} surprise {peaks[high]:.1f}, {low} {peaks[low]:.1f}"))


def triage(
    table: FeatureTable,
    scores: Mapping[str, np.ndarray],
    *,
    tick_s: float,
    detected_drops: Mapping[str, tuple[int | None, str]] | None = None,
    paths: Mapping[str, str] | None = None,
) -> list[TrialTriage]:
    """Every trial of `table`, worst first.

    `scores`: `evaluation.scores.score_table(detector, table)` (its ``policy_alarm`` and ``surprise_<member>``
    columns); `detected_drops`: trial -> (drop stamp or None, its source) from the recordings; `paths`: trial ->
    recording. Ties keep held-out trials before training ones, then trial id order.
    """
    sub = table  # every sensor of the dataset is checked for staleness, not only the model's
    surprise_cols = {k[len("surprise_"):]: np.asarray(v, float) for k, v in scores.items() if k.startswith("surprise_")}
    if len(scores["trial_id"]) != len(sub) or not (np.asarray(scores["trial_id"]) == sub.trial_id).all():
        raise TriageError("the scores are not the dataset's rows (score the same dataset)")
    out: list[TrialTriage] = []
    for a, b in trial_runs(sub.trial_id):
        tid = str(sub.trial_id[a])
        findings: list[Finding] = []
        t_drop = sub.t_drop_s[a:b]
        has_drop, detected, delay, false_alarms = _events(findings, scores["policy_alarm"][a:b], t_drop, tick_s)
        stale = _sensors(findings, sub.stale[a:b], sub.modalities)
        offset = _label(findings, _drop_ns(sub.stamp_ns[a:b], t_drop),
                        None if detected_drops is None else detected_drops.get(tid))
        _disagreement(findings, {m: v[a:b] for m, v in surprise_cols.items()}, t_drop)
        out.append(TrialTriage(
            trial_id=tid, object=str(sub.object[a]), condition=str(sub.condition[a]),
            split=_trial_split(np.asarray(scores["split"][a:b])), has_drop=has_drop, detected=detected,
            delay_s=delay, false_alarms=false_alarms, label_offset_s=offset, stale=stale, findings=findings,
            path=None if paths is None else paths.get(tid)))
    return sorted(out, key=lambda t: (-t.score, t.split == "train", t.trial_id))


def triage_dataset(table: FeatureTable, detector, *, recordings: Sequence[Path | str] = (), profile=None,
                   engine=None, model_path: Path | str | None = None, on_progress=None,
                   source: str = "dataset") -> tuple[list[TrialTriage], list[str]]:
    """Score `table` with `detector` and rank its trials (see `triage`); with `recordings`, each trial's drop is
    compared with the one detected in its recording, and the queue knows where each trial is.

    Returns the ranking and the problems met (recordings that did not open, dataset trials not among them).
    """
    from slipviz.evaluation.scores import score_table
    from slipviz.labels.auto import open_metas

    table.for_model(detector, source)  # before the recordings open: a table the model cannot read is said first
    detected = paths = None
    problems: list[str] = []
    if recordings:
        metas, problems = open_metas(recordings, profile=profile, engine=engine)
        if not metas:
            why = f" ({problems[0]})" if len(problems) == 1 else f" ({len(problems)} failed, the first: {problems[0]})" if problems else ""
            raise TriageError(f"none of the recordings under {', '.join(map(str, recordings))} opened{why}; "
                              "pass the bags or trial folders the dataset was built from")
        detected = {m.trial_id: (m.drop_ns, m.drop_source) for m in metas}
        # absolute: `label review --queue` runs from any folder (relative paths held only where triage ran)
        paths = {m.trial_id: str(Path(m.source).resolve()) for m in metas}
        absent = [t for t in table.trials() if t not in paths]
        if len(absent) == len(table.trials()):
            raise TriageError(f"none of the dataset's {len(absent)} trials is among the recordings given "
                              f"(e.g. {absent[0]}); pass the bags or trial folders the dataset was built from")
        if absent:
            problems.append(f"{len(absent)} dataset trial(s) not among the recordings (e.g. {absent[0]}): "
                            "their labels are not compared and they cannot be viewed")
    scores = score_table(detector, table, engine=engine, on_progress=on_progress, model_path=model_path, source=source)
    ranked = triage(table, scores, tick_s=detector.policy.tick_s, detected_drops=detected, paths=paths)
    return ranked, problems


def queue_dict(ranked: Sequence[TrialTriage], *, dataset: str, model: str, policy: str) -> dict:
    """The queue file's content: the ranked trials with their findings and recordings."""
    return {"version": QUEUE_VERSION, "kind": "slipviz-triage-queue", "dataset": dataset, "model": model,
            "policy": policy, "trials": [t.as_dict() for t in ranked]}


def read_queue(path: Path | str) -> list[dict]:
    """The trials of a queue file written by `slipviz triage` (in its order); TriageError (one line) otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise TriageError(f"{path}: queue not found; write one with `slipviz triage DS --model M --recordings DIR "
                          "--save queue.rrd` (queue.json beside it) or `--json > queue.json`") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TriageError(f"{path}: not a triage queue ({type(exc).__name__}); write one with `slipviz triage ... --json`") from None
    if not isinstance(data, dict) or data.get("kind") != "slipviz-triage-queue" or not isinstance(data.get("trials"), list):
        raise TriageError(f"{path}: not a triage queue (no slipviz-triage-queue header); write one with `slipviz triage ... --json`")
    if data.get("version") != QUEUE_VERSION:
        raise TriageError(f"{path}: queue version {data.get('version')!r}, this slipviz reads {QUEUE_VERSION}; rerun `slipviz triage`")
    trials = [t for t in data["trials"] if isinstance(t, dict) and isinstance(t.get("trial_id"), str)]
    if len(trials) != len(data["trials"]):
        raise TriageError(f"{path}: some queue entries have no trial_id; rerun `slipviz triage`")
    return trials
