"""Evaluation reports: the paper's Table II shape, per-group metrics, figures.

A result is one trained model's test scores plus what produced it. Reports
collect results into rows = sensor sets, columns = condition x metric, and
write them as Markdown, CSV and JSON beside PNG figures.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from slipviz.evaluation.metrics import event_summary, frame_metrics, trial_events
from slipviz.features.modalities import sensor_sets
from slipviz.recordings.types import CONDITIONS

METRICS = ("auroc", "auprc_ap", "f1")
METRIC_TITLES = {"auroc": "AUROC", "auprc_ap": "AUPRC (AP)", "auprc_trapezoid": "AUPRC (trapezoid)", "f1": "F1"}

#: Table II of the paper (book only): sensor set -> condition -> (AUROC, AUPRC, F1)
PAPER_TABLE_II: dict[str, dict[str, tuple[float, float, float]]] = {
    "multimodal": {"standing": (0.9904, 0.9883, 0.8940), "moving": (0.9323, 0.8276, 0.8188), "disturbance": (0.9199, 0.7865, 0.8342)},
    "force-torque": {"standing": (0.9867, 0.9832, 0.8891), "moving": (0.6589, 0.4006, 0.2032), "disturbance": (0.6681, 0.4107, 0.2173)},
    "RGB": {"standing": (0.9580, 0.9096, 0.8729), "moving": (0.8762, 0.7236, 0.6559), "disturbance": (0.7826, 0.6616, 0.5826)},
    "depth": {"standing": (0.9309, 0.9105, 0.7747), "moving": (0.8456, 0.7747, 0.7571), "disturbance": (0.5207, 0.3565, 0.2227)},
    "microphone": {"standing": (0.9188, 0.8884, 0.7970), "moving": (0.7264, 0.6508, 0.5486), "disturbance": (0.6490, 0.4884, 0.3662)},
}


#: sensor sets (modality table) in the paper's Table II row order, the sets the paper lacks after them
SENSOR_SETS: dict[str, tuple[str, ...]] = dict(
    sorted(sensor_sets().items(), key=lambda item: list(PAPER_TABLE_II).index(item[0]) if item[0] in PAPER_TABLE_II else len(PAPER_TABLE_II))
)
#: the fused set of the authors' published tables (F/T weight + MFCC): what "multimodal" is on them
TABLE_FUSION = "ft+mic"  # named as sensor_set_name names any other combination
SENSOR_SETS[TABLE_FUSION] = ("ft", "mic")


#: how a late-fusion result's row is named: its sensor set and this suffix (the early one keeps the bare name)
LATE_SUFFIX = " (late fusion)"


def sensor_set_name(modalities: Sequence[str]) -> str:
    for name, mods in SENSOR_SETS.items():
        if tuple(modalities) == mods:
            return name
    return "+".join(modalities)


@dataclass
class Result:
    """Test scores of one model, with the rows' context."""

    modalities: tuple[str, ...]
    condition: str  # the condition the model was trained and tested on, or "all"
    protocol: str
    threshold: float
    score: np.ndarray
    label: np.ndarray
    trial_id: np.ndarray
    object: np.ndarray
    pattern: np.ndarray
    row_condition: np.ndarray
    t_drop_s: np.ndarray
    extra: dict = field(default_factory=dict)  # sap / recon scores, training summary

    @property
    def sensor_set(self) -> str:
        return sensor_set_name(self.modalities)

    @property
    def fusion(self) -> str:
        """"late" for a FusedDetector's result (model/fusion.py), else "early" (the paper's one detector)."""
        stored = self.extra.get("fusion")
        if stored:
            return str(stored)
        return "late" if "rule" in self.extra.get("training", {}) else "early"  # result files written before "fusion"

    @property
    def row_name(self) -> str:
        """The report row: the sensor set, marked when late-fused so both fusions of one set show side by side."""
        return self.sensor_set + (LATE_SUFFIX if self.fusion == "late" else "")

    def member_metrics(self) -> dict[str, float]:
        """A late-fused result's test AUROC per member (from its stored surprises; {} for an early one)."""
        out = {}
        for kind, values in self.extra.get("scores", {}).items():
            if kind.startswith("surprise_"):
                out[kind[len("surprise_"):]] = frame_metrics(self.label, values, np.inf).auroc
        return out

    def metrics(self, mask: np.ndarray | None = None, score: np.ndarray | None = None) -> dict:
        s = self.score if score is None else score
        m = np.ones(len(s), bool) if mask is None else mask
        return frame_metrics(self.label[m], s[m], self.threshold).as_dict()

    def events(self) -> dict | None:
        """Per-trial detection, delay and false alarms; None under the per-sample protocol, whose test rows
        are a sample of each trial's frames (onsets across the gaps would mean nothing)."""
        if self.protocol == "paper":
            return None
        return event_summary(trial_events(self.trial_id, self.t_drop_s, self.label, self.score > self.threshold))

    def row_conditions(self) -> list[str]:
        """The conditions of the test rows, in Table II's order, then any other."""
        present = set(map(str, self.row_condition))
        return [c for c in CONDITIONS if c in present] + sorted(present - set(CONDITIONS))

    def rows_of(self, condition: str | None) -> np.ndarray:
        """Row mask of one condition's trials (a condition is a trial's), or every row."""
        return np.ones(len(self.score), bool) if condition is None else self.row_condition == condition

    def policy_never_fires(self) -> bool:
        """Whether the model's alarm policy can raise no alarm (its threshold is infinite); False without one."""
        stored = self.extra.get("policy")
        if not stored:
            return False
        from slipviz.model.policy import AlarmPolicy

        return AlarmPolicy.from_dict(stored["rule"]).never_fires

    def policy_events(self, condition: str | None = None) -> dict | None:
        """Events at the model's alarm policy (None without one): drops detected within 0.5 s, median / p90
        delay, false alarms (alarm onsets of normal operation) per minute with the minutes counted over; on one
        condition's test trials when given."""
        stored = self.extra.get("policy")
        if stored is None or self.protocol == "paper":
            return None
        from slipviz.evaluation.policy import evaluate
        from slipviz.model.policy import AlarmPolicy

        policy = AlarmPolicy.from_dict(stored["rule"])
        m = self.rows_of(condition)
        return {"policy": policy.describe(), "never_fires": policy.never_fires,
                **evaluate(policy, self.score[m], self.trial_id[m], self.t_drop_s[m]).as_dict()}

    def detection_at_budget(self, budget_per_min: float = 1.0, condition: str | None = None) -> dict | None:
        """Oracle figure: the most drops any alarm policy of the grid detects within 0.5 s on these test trials (or
        one condition's) at <= budget false alarms per minute (tuned on those trials themselves: a ceiling, not a
        result)."""
        if self.protocol == "paper":
            return None
        # tuning the policy grid on the test rows takes ~1 s per 300 rows, and a report asks for it twice (its JSON
        # summary and the alarms table): kept per budget (a Result's arrays are not changed after it is made)
        cache = self.__dict__.setdefault("_ceilings", {})
        key = (budget_per_min, condition)
        if key not in cache:
            from slipviz.evaluation.policy import detection_at_budget

            m = self.rows_of(condition)
            cache[key] = detection_at_budget(self.score[m], self.trial_id[m], self.t_drop_s[m], budget_per_min).as_dict()
        return dict(cache[key])

    def per_condition(self) -> bool:
        """A model tested on several conditions at once: its figures are also given per condition."""
        return self.condition == "all" and len(self.row_conditions()) > 1

    def summary(self) -> dict:
        by = {}
        for key, column in (("object", self.object), ("pattern", self.pattern), ("condition", self.row_condition)):
            by[key] = {str(v): self.metrics(column == v) for v in sorted(set(column.tolist()))}
        scores = {"nap": self.metrics()}
        for kind, values in self.extra.get("scores", {}).items():
            scores[kind] = {k: v for k, v in frame_metrics(self.label, values, np.inf).as_dict().items() if k.startswith("au")}
        return {
            "sensor_set": self.sensor_set,
            "fusion": self.fusion,
            "modalities": list(self.modalities),
            "condition": self.condition,
            "protocol": self.protocol,
            "threshold": self.threshold,
            "overall": self.metrics(),
            "scores": scores,
            "events": self.events(),
            "events_at_policy": self.policy_events(),
            "detection_at_1_false_alarm_per_min_oracle": self.detection_at_budget(1.0),
            "by_condition_at_policy": ({c: {"events_at_policy": self.policy_events(c),
                                            "detection_at_1_false_alarm_per_min_oracle": self.detection_at_budget(1.0, c)}
                                        for c in self.row_conditions()} if self.per_condition() else {}),
            "by": by,
            **{k: v for k, v in self.extra.items() if k != "scores"},
        }


def result_sets(results: Sequence[Result]) -> list[str]:
    """The report rows of `results`: Table II's order first, then the others (e.g. ft+mic of the real tables);
    a set's late fusion right after its early one."""
    present = {r.row_name for r in results}
    ordered = [n for base in SENSOR_SETS for n in (base, base + LATE_SUFFIX) if n in present]
    return ordered + sorted(present - set(ordered))


def table_ii(results: Sequence[Result], protocol: str, conditions: Sequence[str],
             sets: Sequence[str] | None = None) -> list[dict]:
    """Rows = sensor sets (default: every set of the results), one column per condition x metric, for one protocol.

    Every result is shown: a sensor set with several results for one condition
    (two ablations evaluated together) gets a row for each, numbered.
    """
    rows = []
    for name in result_sets(results) if sets is None else sets:
        matches = {c: [r for r in results if r.protocol == protocol and r.row_name == name and r.condition == c]
                   for c in conditions}
        for k in range(max(1, *(len(m) for m in matches.values()))):
            row: dict = {"sensors": name if k == 0 else f"{name} ({k + 1})"}
            for cond in conditions:
                m = matches[cond][k].metrics() if k < len(matches[cond]) else {}
                for metric in METRICS:
                    row[f"{cond}:{metric}"] = m.get(metric, float("nan"))
            rows.append(row)
    return rows


def _fmt(x: float) -> str:
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.4f}".lstrip("0") if x < 1 else f"{x:.3f}"


def table_markdown(results: Sequence[Result], conditions: Sequence[str], protocols: Sequence[str]) -> str:
    """Markdown: for each sensor set, our numbers per protocol beside the paper's."""
    head = ["sensors", "source"] + [f"{METRIC_TITLES[m]} {c}" for m in METRICS for c in conditions]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in result_sets(results):
        for protocol in protocols:
            label = {"trial": "slipviz, split by trial", "paper": "slipviz, paper protocol"}.get(protocol, protocol)
            for row in table_ii(results, protocol, conditions, [name]):
                cells = [row["sensors"], label] + [_fmt(row[f"{c}:{m}"]) for m in METRICS for c in conditions]
                lines.append("| " + " | ".join(cells) + " |")
        paper = PAPER_TABLE_II.get(name)  # the late-fusion row has no paper row of its own
        if paper:
            cells = [name, "paper (book only)"] + [
                _fmt(paper[c][i]) if c in paper else "—" for i, _ in enumerate(METRICS) for c in conditions
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def alarm_table_markdown(results: Sequence[Result]) -> str:
    """Per model (split by trial): frame AUROC / AP beside what the alarm policy does on the test trials.

    False alarms are alarm onsets during normal operation (before the drop), per minute of it; a drop counts
    as detected when an alarm starts within 0.5 s after it. The last column is the ceiling at 1 false alarm per
    minute: the best policy of the grid chosen on the test trials themselves.
    """
    head = ["sensors", "condition", "AUROC", "AP", "alarm policy", "drops detected <= 0.5 s", "median / p90 delay",
            "false alarms / min", "normal minutes", "ceiling: detected at <= 1 FA/min (policy tuned on test)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = {name: i for i, name in enumerate(result_sets(results))}
    shown = sorted((r for r in results if r.protocol == "trial"), key=lambda r: (order[r.row_name], r.condition))
    for r in shown:
        # a model of every condition: its row, then one per condition (the same policy on that condition's trials)
        for condition in [None] + (r.row_conditions() if r.per_condition() else []):
            m = r.metrics(r.rows_of(condition))
            at, ceiling = r.policy_events(condition), r.detection_at_budget(1.0, condition)
            if at is None:
                cells = ["—"] * 5
            else:
                delays = f"{at['delay_median_s']:.2f} / {at['delay_p90_s']:.2f} s" if at["detected"] else "—"
                cells = [at["policy"], f"{at['detected']}/{at['drops']} ({at['detection_rate']:.0%})", delays,
                         f"{at['false_alarms_per_min']:.2f}", f"{at['normal_min']:.1f}"]
            cells.append(f"{ceiling['detected']}/{ceiling['drops']} ({ceiling['detection_rate']:.0%})")
            where = r.condition if condition is None else f"{r.condition}: {condition}"
            lines.append("| " + " | ".join([r.row_name, where, _fmt(m["auroc"]), _fmt(m["auprc_ap"]), *cells]) + " |")
    return "\n".join(lines) + "\n"


def member_table_markdown(results: Sequence[Result]) -> str:
    """Per late-fused result: the rule chosen on validation, its test AUROC and each member's (which sensor carries it)."""
    fused = [r for r in results if r.fusion == "late"]
    members = list(dict.fromkeys(name for r in fused for name in r.member_metrics()))
    head = ["sensors", "condition", "protocol", "rule (chosen on validation)", "fused AUROC", *members]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in fused:
        per = r.member_metrics()
        rule = r.extra.get("training", {}).get("rule", "—")
        cells = [r.sensor_set, r.condition, r.protocol, rule, _fmt(r.metrics()["auroc"]),
                 *(_fmt(per.get(name, float("nan"))) for name in members)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(results: Sequence[Result], conditions: Sequence[str], protocols: Sequence[str]) -> str:
    buf = io.StringIO()
    fields = ["protocol", "sensors"] + [f"{c}:{m}" for c in conditions for m in METRICS]
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    for protocol in protocols:
        for row in table_ii(results, protocol, conditions):
            writer.writerow({"protocol": protocol, **row})
    return buf.getvalue()


def write_report(results: Sequence[Result], out_dir: Path | str, conditions: Sequence[str] | None = None) -> dict[str, Path]:
    """report.md, report.csv, report.json and figures/*.png under out_dir; returns the paths."""
    from slipviz.errors import SlipvizError

    if not results:
        raise SlipvizError("no results to report; train or ablate first")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    conditions = list(conditions or dict.fromkeys(r.condition for r in results))
    protocols = list(dict.fromkeys(r.protocol for r in results))
    from slipviz.atomic import atomic_write_bytes

    sources = sorted({str(r.extra.get("threshold_source", "unknown")) for r in results})
    md = "# slipviz evaluation\n\nTable II shape: rows = sensors, columns = metric x condition. " \
         "AUPRC is average precision; the authors' trapezoid AUPRC is in report.json. " \
         f"F1 at each model's threshold ({'; '.join(sources)}).\n\n" + table_markdown(results, conditions, protocols)
    if any(r.protocol == "trial" for r in results):
        md += ("\n## Alarms at the operating point (split by trial)\n\nEach model's alarm policy, tuned on its "
               "validation trials for at most 1 false alarm per minute, run over the test trials. False alarms are "
               "alarm onsets during normal operation (before the drop), per minute of it; a drop is detected when "
               "an alarm starts within 0.5 s after it. The last column is a ceiling, not a result: the most drops any "
               "policy of the grid detects at <= 1 false alarm per minute when chosen on the test trials themselves."
               "\n\n" + alarm_table_markdown(results))
    if any(r.fusion == "late" for r in results):
        md += ("\n## Late fusion: each member's test AUROC\n\nA late-fused model keeps one detector per sensor beside "
               "the early-fused one (member \"early\"), each calibrated on validation normal rows, and combines them "
               "by the rule chosen on the validation trials. Which member carries the score, on the test rows:\n\n"
               + member_table_markdown(results))
    paths = {"md": out / "report.md", "csv": out / "report.csv", "json": out / "report.json"}
    atomic_write_bytes(paths["md"], md.encode())
    atomic_write_bytes(paths["csv"], table_csv(results, conditions, protocols).encode())
    summary = {"results": [r.summary() for r in results], "paper_table_ii": PAPER_TABLE_II}
    atomic_write_bytes(paths["json"], json.dumps(summary, indent=2, default=float).encode())
    paths.update(write_figures(results, out / "figures"))
    return paths


def write_figures(results: Sequence[Result], out_dir: Path) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import roc_curve

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}

    def save(fig, path: Path) -> None:  # through a buffer: no half-written PNG under the final name
        import io

        from slipviz.atomic import atomic_write_bytes

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        atomic_write_bytes(path, buf.getvalue())
        plt.close(fig)

    main = next((r for r in results if r.row_name == "multimodal"), results[0])

    fig, ax = plt.subplots(figsize=(6, 5))
    for obj in sorted(set(main.object.tolist())):
        m = main.object == obj
        if 0 < main.label[m].sum() < m.sum():
            fpr, tpr, _ = roc_curve(main.label[m], main.score[m])
            ax.plot(fpr, tpr, label=f"{obj} ({main.metrics(m)['auroc']:.3f})")
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title=f"ROC per object ({main.sensor_set}, {main.protocol})")
    ax.legend(fontsize=7)
    paths["roc"] = out_dir / "roc_per_object.png"
    save(fig, paths["roc"])

    fig, ax = plt.subplots(figsize=(6, 4))
    log = np.log10(np.maximum(main.score, 1e-12))
    ax.hist(log[main.label == 0], bins=50, alpha=0.6, density=True, label="normal")
    ax.hist(log[main.label == 1], bins=50, alpha=0.6, density=True, label="slip")
    ax.axvline(np.log10(max(main.threshold, 1e-12)), color="k", ls="--", label="threshold")
    ax.set(xlabel="log10 NAP score", ylabel="density", title="score distributions")
    ax.legend()
    paths["scores"] = out_dir / "score_distributions.png"
    save(fig, paths["scores"])

    fig, ax = plt.subplots(figsize=(7, 4))
    sets = [r for r in results if r.protocol == main.protocol]
    names = list(dict.fromkeys(r.row_name for r in sets))
    data = [[r.metrics()["auroc"] for r in sets if r.row_name == n] for n in names]
    ax.boxplot(data, tick_labels=names)
    ax.set(ylabel="AUROC", title="AUROC by sensor (over conditions)")
    paths["box"] = out_dir / "auroc_by_sensor.png"
    save(fig, paths["box"])
    return paths


# ---------------------------------------------------------------- results on disk

_RESULT_ARRAYS = ("score", "label", "trial_id", "object", "pattern", "row_condition", "t_drop_s")


#: conditions in the order the paper's Table II shows them; others follow as found
CONDITION_ORDER = ("standing", "moving", "disturbance", "all")


#: what to do about a policy that never fires: with the model file at hand (train) ...
MODEL_FIX = ("its alarms at the policy are none; give it more validation trials, or tune a budget with "
             "`slipviz threshold MODEL --dataset DS --max-false-alarms-per-min F --apply`")
#: ... and where no model file is kept (ablate's results, evaluate's report)
NO_MODEL_FIX = ("give them more validation trials, or train the one you need and tune it: "
                "`slipviz threshold MODEL --dataset DS --max-false-alarms-per-min F --apply`")


def warn_silent_policies(results: Sequence[Result], where: Path | str, fix: str = NO_MODEL_FIX) -> str | None:
    """One warning line (and its text) naming the models whose alarm policy never fires, or None.

    Their detection figures at the policy are zeros by construction, not a measurement: said where the
    policy is chosen (train, ablate) and reported (evaluate), so "0/8 detected" is not read as a result.
    """
    from slipviz.errors import warn
    from slipviz.features.dataset import listed
    from slipviz.model.policy import NEVER_FIRES

    silent = [f"{r.row_name} [{r.condition}]" for r in results if r.policy_never_fires()]
    if not silent:
        return None
    return warn(where, f"the alarm policy of {len(silent)} model(s) {NEVER_FIRES}: {listed(silent)}", fix)


def evaluate_results(paths: Sequence[Path | str], out_dir: Path | str) -> tuple[list[Result], dict[str, Path]]:
    """What `slipviz evaluate` does: result files (or folders of them) -> the report under out_dir."""
    from slipviz.errors import SlipvizError

    files: list[Path] = []
    for p in map(Path, paths):
        files.extend(sorted(p.glob("*.npz")) if p.is_dir() else [p])
    if not files:
        raise SlipvizError(f"no result files in {', '.join(map(str, paths))}; run `slipviz ablate` first")
    loaded = [load_result(f) for f in files]
    found = list(dict.fromkeys(r.condition for r in loaded))
    conditions = [c for c in CONDITION_ORDER if c in found] + [c for c in found if c not in CONDITION_ORDER]
    warn_silent_policies(loaded, out_dir)
    return loaded, write_report(loaded, out_dir, conditions)


def save_result(result: Result, path: Path | str) -> None:
    """One result as .npz (no pickle): arrays + a JSON header."""
    from slipviz.features.dataset import save_npz

    arrays = {name: np.asarray(getattr(result, name)) for name in _RESULT_ARRAYS}
    for name in ("trial_id", "object", "pattern", "row_condition"):
        arrays[name] = arrays[name].astype(str)
    for kind, values in result.extra.get("scores", {}).items():
        arrays[f"score__{kind}"] = np.asarray(values)
    header = {
        "modalities": list(result.modalities),
        "condition": result.condition,
        "protocol": result.protocol,
        "threshold": result.threshold,
        "extra": {k: v for k, v in result.extra.items() if k != "scores"},
    }
    save_npz(Path(path), arrays, json.loads(json.dumps(header, default=float)))


def load_result(path: Path | str) -> Result:
    from slipviz.features.dataset import load_npz
    from slipviz.errors import SlipvizError

    if not Path(path).exists():
        raise SlipvizError(f"{path}: no such result file or folder; run `slipviz ablate` or `slipviz train --result` first")
    try:
        arrays, header = load_npz(Path(path))
    except Exception:
        raise SlipvizError(f"{path}: not a slipviz result file; rerun `slipviz ablate` or `slipviz train --result`") from None
    if "ft_mode" in header and "protocol" not in header:  # `evaluate ds.npz`, the --model forgotten
        raise SlipvizError(f"{path}: is a dataset, not a result file; judge a model on it with "
                           f"`slipviz evaluate --model MODEL {path}`")
    try:
        extra = dict(header.get("extra", {}))
        extra["scores"] = {k[len("score__") :]: v for k, v in arrays.items() if k.startswith("score__")}
        return Result(
            modalities=tuple(header["modalities"]),
            condition=header["condition"],
            protocol=header["protocol"],
            threshold=float(header["threshold"]),
            extra=extra,
            **{name: arrays[name] for name in _RESULT_ARRAYS},
        )
    except (KeyError, TypeError, ValueError):
        raise SlipvizError(f"{path}: not a slipviz result file; rerun `slipviz ablate` or `slipviz train --result`") from None


def result_filename(result: Result) -> str:
    late = "__late" if result.fusion == "late" else ""  # both fusions of one set are two files
    return f"{result.protocol}__{result.condition}__{result.sensor_set}{late}.npz".replace("/", "_")
