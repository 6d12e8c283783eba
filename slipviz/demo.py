"""The main job on the embedded default: `slipviz demo`.

Committed synthetic recordings -> cached features -> a detector trained on the
normal rows of the training trials (or the one trained before, when nothing it
depends on changed) -> the held-out trials scored and evaluated -> one review
.rrd with every trial, its sensors, labels and NAP lane.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from slipviz import __version__
from slipviz.evaluation.experiment import TrainConfig, fit_detector, score_rows, tune_policy_for, whitening_line
from slipviz.evaluation.report import Result
from slipviz.evaluation.split import make_split
from slipviz.features.dataset import FEATURES_VERSION, assemble, load_trials, recording_fingerprint
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.model.contract import load_model
from slipviz.model.learned import LearnedDetector
from slipviz.errors import SlipvizError
from slipviz.recordings.source import find_recordings

DEMO_RECORDINGS = Path("recordings/demo")
LABELS_NAME = "labels.toml"


#: the detectors the demo trains side by side: the paper's, and the hybrid that learns from the labelled drops
DEMO_DETECTORS = ("paper", "hybrid")
#: the one the demo recommends: its figures come first and its triage orders the review
RECOMMENDED = "hybrid"
#: the model file of each (the viewer's lane is named by the file's stem)
MODEL_NAMES = {"paper": "multimodal", "hybrid": "hybrid"}


@dataclass
class DemoModel:
    kind: str  # DEMO_DETECTORS
    path: Path
    cached: bool
    result: Result
    training: str = ""  # what it learned from, or the NAP shrinkage and why


@dataclass
class DemoResult:
    recordings: Path
    n_trials: int
    excluded: dict[str, str]
    models: dict[str, DemoModel]
    rrd: Path | None
    split: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    featured: str | None = None  # the trial the review opens on: the worst held-out trial with a drop
    #: trials in each part of the split (train / val / test)
    trials: dict[str, int] = field(default_factory=dict)
    #: the held-out trials, worst first (triage of the model the demo recommends), and why each is there
    queue: dict[str, str] = field(default_factory=dict)

    @property
    def result(self) -> Result:
        """The paper detector's test result (its figures are what earlier demos printed)."""
        return self.models["paper"].result


#: what an engineer would keep switched on (issue "alarms engineers can trust"): the demo says whether it is met
TARGET_FALSE_ALARMS_PER_MIN = 1.0
TARGET_MEDIAN_DELAY_S = 0.2


def normal_time(minutes: float) -> str:
    """Minutes of normal operation as an engineer reads them: seconds under two minutes (tenths under one, so a
    rate per minute can be checked against it)."""
    seconds = minutes * 60
    return f"{seconds:.1f} s" if seconds < 60 else f"{seconds:.0f} s" if minutes < 2 else f"{minutes:.1f} min"


def events_line(at: dict) -> str:
    """The one detection count of a detector at its stored policy, with the normal time its false alarms were
    counted over."""
    delay = f" (median {at['delay_median_s']:.2f} s after the drop)" if at["detected"] else ""
    return (f"{at['detected']} of {at['drops']} drops caught within 0.5 s{delay}, {at['false_alarms']} false "
            f"alarm(s) in {normal_time(at['normal_min'])} of normal carrying")


def alarm_verdict(at: dict) -> str:
    """One plain sentence on the test trials' events at the alarm policy against the target: every drop detected
    within 0.5 s, <= 1 false alarm per minute of normal operation, median delay <= 0.2 s."""
    missing = []
    if at["detected"] < at["drops"]:
        missing.append(f"missed {at['drops'] - at['detected']} of {at['drops']} drops")
    if not at["false_alarms_per_min"] <= TARGET_FALSE_ALARMS_PER_MIN:
        missing.append(f"{at['false_alarms']} false alarm(s) in {normal_time(at['normal_min'])} = "
                       f"{at['false_alarms_per_min']:.2f}/min (target <= {TARGET_FALSE_ALARMS_PER_MIN:g})")
    if at["detected"] and not at["delay_median_s"] <= TARGET_MEDIAN_DELAY_S:
        missing.append(f"median delay {at['delay_median_s']:.2f} s (target <= {TARGET_MEDIAN_DELAY_S:g} s)")
    if not missing:
        return (f"verdict: target met: every held-out drop caught within 0.5 s, {at['false_alarms_per_min']:.2f} "
                f"false alarms per minute, median delay {at['delay_median_s']:.2f} s")
    return "verdict: target NOT met: " + "; ".join(missing)


def ensure_recordings(recordings: Path | None, work_dir: Path, notes: list[str]) -> Path:
    """The committed demo set, or (outside a checkout) the same set generated into work_dir."""
    if recordings is not None:
        if not Path(recordings).exists():
            raise SlipvizError(f"{recordings}: no such folder; give the recordings to run the demo on")
        return Path(recordings)
    if DEMO_RECORDINGS.exists():
        return DEMO_RECORDINGS
    from slipviz.recordings.synth.generate import demo_plan, earlier_manifest, generate_set

    target = work_dir / "demo-recordings"
    plan = demo_plan()
    earlier = earlier_manifest(target)
    listed = {t["trial_id"] for t in earlier["trials"]} if earlier is not None else set()
    if not {spec.trial_id for spec in plan} <= listed:  # none yet, or a run cut short: generate_set completes it
        notes.append(f"{DEMO_RECORDINGS} not found here: generated the demo set into {target}")
        generate_set(target, plan, "ros2-mcap", workers=0, command=f"slipviz synth {target} --demo")
    if not (target / LABELS_NAME).exists():
        exclude_failed(target / LABELS_NAME, plan)
    return target


#: why the committed demo labels leave a failed trial out (recordings/demo/labels.toml)
FAILED_REASON = "failed trial: the object stayed caught in the gripper"


def exclude_failed(store_path: Path, plan) -> None:
    """The labels the committed demo set carries: its failed trials (the object never fell) excluded. Without
    them a generated set counts those trials as drops nobody could catch (the hybrid missed 4 of 6)."""
    from slipviz.labels.store import LabelStore

    store = LabelStore(store_path, user="slipviz-demo")
    for spec in plan:
        if spec.failed:
            store.exclude(spec.trial_id, FAILED_REASON)


def model_key(paths: list[Path], labels: Path | None, config: TrainConfig, split_trials: dict | None = None) -> str:
    """Changes when a recording, the labels, the training settings, the split or slipviz change."""
    settings = {**config.__dict__, "resolved": config.detector_kwargs(),  # a change of the defaults changes the key
                "fitted_on": "one thread",  # models cached before fits were pinned to one thread are refitted
                # a model cached under another split has trained on trials that are now test trials
                "split": split_trials or {},
                # the learned member's defaults (its windows) are not in the config: a change of them retrains
                "learned_defaults": LearnedDetector().get_params()}
    h = hashlib.sha1(f"{__version__}|{FEATURES_VERSION}|{json.dumps(settings, sort_keys=True, default=str)}".encode())
    for p in paths:
        h.update(recording_fingerprint(p).encode())
    if labels is not None and labels.exists():
        h.update(labels.read_bytes())
    return h.hexdigest()[:16]


def _stage(stage: str, total: int, on_progress) -> Callable[[str], None]:
    """A per-item callback reporting (stage, done, total) to on_progress."""
    done = 0

    def step(_item: str = "") -> None:
        nonlocal done
        done += 1
        if on_progress:
            on_progress(stage, done, total)

    return step


def run_demo(
    recordings: Path | None = None,
    out_dir: Path = Path("out"),
    work_dir: Path = Path(".slipviz"),
    seed: int = 0,
    epochs: int = 20,
    write_rrd: bool = True,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> DemoResult:
    """Run the demo; on_progress(stage, done, total) reports each step."""
    notes: list[str] = []
    recordings = ensure_recordings(recordings, work_dir, notes)
    paths = find_recordings([recordings])
    if not paths:
        raise SlipvizError(f"{recordings}: no recordings inside; regenerate with `slipviz synth {recordings} --demo`")
    labels_path = recordings / LABELS_NAME
    labels = {}
    if labels_path.exists():
        from slipviz.labels.store import LabelStore

        labels = LabelStore(labels_path).overrides()

    trials = load_trials(paths, cache_dir=work_dir / "cache", on_progress=_stage("features", len(paths), on_progress))
    table = assemble(trials, labels, PAPER_MODALITIES)
    split = make_split(table, "trial", seed)
    models = {kind: _demo_model(kind, table, split, paths, labels_path, work_dir, seed, epochs, on_progress)
              for kind in DEMO_DETECTORS}
    queue, featured = held_out_queue(table, split, models[RECOMMENDED].path)
    rrd = None
    if write_rrd:
        rrd = write_review(paths, [m.path for m in models.values()], labels_path if labels_path.exists() else None,
                           out_dir, on_progress, queue=queue)
    return DemoResult(
        recordings=recordings, n_trials=len(table.trials()), excluded=table.excluded, models=models, rrd=rrd,
        split=split.describe(table.label), notes=notes, featured=featured, queue=queue,
        trials={part: len(ids) for part, ids in split.trials(table.trial_id).items()},
    )


def held_out_queue(table, split, model_path: Path) -> tuple[dict[str, str], str | None]:
    """The held-out trials worst first by `slipviz triage` (missed drops, false alarms, ...) of the model at
    `model_path`, each with why; and the trial the review opens on: the worst of them with a drop."""
    from slipviz.evaluation.scores import score_table
    from slipviz.evaluation.triage import triage

    held_out = set(map(str, table.trial_id[split.test]))
    sub = table.select(np.isin(table.trial_id, sorted(held_out)))
    detector = load_model(model_path)
    ranked = triage(sub, score_table(detector, sub, model_path=model_path), tick_s=detector.policy.tick_s)
    queue = {t.trial_id: (t.why if t.findings else "held out, nothing found") for t in ranked}
    featured = next((t.trial_id for t in ranked if t.has_drop), None)
    return queue, featured


def _demo_model(kind: str, table, split, paths, labels_path: Path, work_dir: Path, seed: int, epochs: int,
                on_progress) -> DemoModel:
    """One detector of the demo: trained and cached (or the one cached before), its test trials scored."""
    from slipviz.evaluation.experiment import training_summary

    config = TrainConfig(seed=seed, max_epochs=epochs, detector=kind)
    # named by what it is: the viewer's legend shows the file's stem
    model_path = work_dir / f"demo-model-{model_key(paths, labels_path, config, split.trials(table.trial_id))}" / f"{MODEL_NAMES[kind]}.slipviz"
    model_path.parent.mkdir(parents=True, exist_ok=True)
    cached = model_path.exists()
    if cached:
        detector = load_model(model_path)
    else:
        detector = fit_detector(table, split, config, PAPER_MODALITIES, verbose=on_progress is not None)
        tune_policy_for(detector, table, split, config)
        detector.save(model_path)
    result = score_rows(detector, table, split.test, "all", "trial")
    training = training_summary(detector).get("learned_line") or whitening_line(detector.detector_)
    return DemoModel(kind, model_path, cached, result, training)


def write_review(paths, model_paths: list[Path], labels: Path | None, out_dir: Path, on_progress=None,
                 queue: dict[str, str] | None = None) -> Path:
    """Every trial with each model's lane into out_dir/demo.rrd (one recording per trial, one blueprint); the
    `queue`'s trials are ranked in it, so `slipviz open out/demo.rrd` starts at the worst."""
    from slipviz.viz.view import save_merged

    return save_merged(paths, list(model_paths), out_dir / "demo.rrd", labels=labels,
                       progress=_stage("review", len(paths), on_progress), queue=queue)
