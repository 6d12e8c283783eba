"""Detector commands: dataset build, train, score, evaluate, ablate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.atomic import check_output_file
from slipviz.cli.app import app, out, progress_bar
from slipviz.errors import SlipvizError

dataset_app = typer.Typer(help="Feature datasets built from recordings (cached).", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")

DEFAULT_CACHE = Path(".slipviz/cache")

Paths = Annotated[list[Path], typer.Argument(help="Recordings: bags, ROS 2 bag folders, trial folders, or folders of them.")]
Seed = Annotated[int, typer.Option(min=0, max=2**32 - 1, help="Seed of the split, the network weights and training.")]
LabelsOpt = Annotated[Optional[Path], typer.Option("--labels", help="Label store (drop times, exclusions) to apply.")]


def _labels(path: Path | None):
    if path is None:
        return {}
    from slipviz.labels.store import LabelStore

    return LabelStore(path).overrides()


def _modalities(text: str | None) -> tuple[str, ...] | None:
    if not text:
        return None
    from slipviz.features.extract import ALL_MODALITIES

    mods = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in mods if m not in ALL_MODALITIES]
    if bad:
        raise SlipvizError(f"unknown modalities {bad}; choose from {', '.join(ALL_MODALITIES)}")
    return mods


def build_table(paths, cache: Path, labels: Path | None, modalities=None, ft_mode="weight", frames: Path | None = None):
    """Recordings (or the authors' synchronised table CSVs) -> FeatureTable, with a progress bar over recordings."""
    from slipviz.features.dataset import assemble, load_trials, table_from_authors
    from slipviz.recordings.source import find_recordings

    if paths and all(Path(p).suffix.lower() == ".csv" for p in paths):
        if len(paths) != 1:
            raise SlipvizError("give one synchronised table CSV at a time")
        table = table_from_authors(paths[0], frames)
        return table.with_modalities(modalities) if modalities else table

    found = find_recordings(paths)
    if not found:
        raise SlipvizError(f"no recordings found under {', '.join(map(str, paths))}; give bags or trial folders")
    with progress_bar("Features", len(found)) as step:
        trials = load_trials(found, cache_dir=cache, on_progress=step)
    if modalities is None:  # every modality all trials share
        common = set.intersection(*(set(t.modalities) for t in trials))
        from slipviz.features.extract import ALL_MODALITIES

        modalities = tuple(m for m in ALL_MODALITIES if m in common)
    return assemble(trials, _labels(labels), modalities, ft_mode)


@dataset_app.command("build")
def dataset_build(
    paths: Paths,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Dataset file (.npz) to write.")] = Path("dataset.npz"),
    cache: Annotated[Path, typer.Option(help="Per-recording feature cache.")] = DEFAULT_CACHE,
    labels: LabelsOpt = None,
    modalities: Annotated[Optional[str], typer.Option(help="Comma-separated modalities; default: all the trials share.")] = None,
    ft: Annotated[str, typer.Option(help="F/T as the paper's 'weight' scalar or the full 6-axis 'wrench'.")] = "weight",
    frames: Annotated[Optional[Path], typer.Option(help="With an authors' table CSV: the folder holding its trial folders (PNG frames).")] = None,
) -> None:
    """Decode recordings into 10 Hz features with labels; cached, so only changed recordings are decoded again.

    An authors' synchronised table CSV (id, mfcc00.., cur_hand_weight, data_dir, now_timegap, label) is read as it is.
    """
    check_output_file(out_path, "dataset", "dataset.npz")
    table = build_table(paths, cache, labels, _modalities(modalities), ft, frames)
    table.save(out_path)
    out.print(
        f"{out_path}: {len(table)} samples ({int(table.label.sum())} slip) from {len(table.trials())} trials, "
        f"modalities {', '.join(table.modalities)}, {len(table.excluded)} excluded"
    )


def _load_table(path: Path):
    from slipviz.features.dataset import FeatureTable

    return FeatureTable.load(path)


def _print_result(result) -> None:
    m = result.metrics()
    ev = result.events()
    events = (
        "events need whole trials (split by trial)" if ev is None else
        f"detected {ev['detected']}/{ev['trials']} trials, median delay {ev['delay_median_s']:.2f} s, "
        f"{ev['false_alarms_per_min']:.2f} false alarms/min"
    )
    out.print(
        f"{result.sensor_set} [{result.protocol} split, {result.condition}]: AUROC {m['auroc']:.4f}  "
        f"AUPRC(AP) {m['auprc_ap']:.4f}  AUPRC(trapezoid) {m['auprc_trapezoid']:.4f}  F1 {m['f1']:.4f}  | {events}",
        markup=False,
    )


def _check_protocols(protocols) -> None:
    from slipviz.evaluation.split import PROTOCOLS

    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise SlipvizError(f"unknown split protocol {bad[0]!r}; use one of {', '.join(PROTOCOLS)}")


@app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="Dataset built with `slipviz dataset build`.")],
    model_out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write.")] = Path("model.slipviz"),
    modalities: Annotated[Optional[str], typer.Option(help="Comma-separated subset of the dataset's modalities.")] = None,
    protocol: Annotated[str, typer.Option(help="'trial' (honest, default) or 'paper' (per-sample split).")] = "trial",
    condition: Annotated[str, typer.Option(help="Train and test on one condition, or 'all'.")] = "all",
    seed: Seed = 0,
    epochs: Annotated[int, typer.Option(help="Maximum epochs.")] = 20,
    patience: Annotated[int, typer.Option(help="Stop after this many epochs without validation improvement.")] = 5,
    quantile: Annotated[float, typer.Option(help="Threshold = this quantile of validation NAP scores.")] = 0.9,
    result_out: Annotated[Optional[Path], typer.Option("--result", help="Also save the test scores (.npz) for `evaluate`.")] = None,
) -> None:
    """Train the autoencoder on normal training rows, set the threshold, report test metrics."""
    from slipviz.evaluation.experiment import TrainConfig, run
    from slipviz.evaluation.report import save_result

    _check_protocols([protocol])
    check_output_file(model_out, "model", "model.slipviz")
    if result_out:
        check_output_file(result_out, "result", "result.npz")
    table = _load_table(dataset)
    config = TrainConfig(seed=seed, protocol=protocol, max_epochs=epochs, patience=patience, threshold_quantile=quantile)
    detector, result, _ = run(table, config, _modalities(modalities), condition, verbose=True)
    detector.save(model_out)
    out.print(f"{model_out}: threshold {detector.threshold_:.4g}")
    _print_result(result)
    if result_out:
        save_result(result, result_out)


@app.command()
def score(
    model: Annotated[Path, typer.Argument(help="Model file.")],
    dataset: Annotated[Path, typer.Argument(help="Dataset (.npz) to score.")],
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Per-frame scores, .csv or .parquet.")] = Path("scores.csv"),
) -> None:
    """Score every frame of a dataset: NAP, SAP, reconstruction error and the alarm."""
    from slipviz.evaluation.scores import score_table, write_scores
    from slipviz.model.contract import load_model

    check_output_file(out_path, "scores", "scores.csv")
    detector = load_model(model)
    frame = score_table(detector, _load_table(dataset))
    write_scores(frame, out_path)
    out.print(f"{out_path}: {len(frame['nap'])} frames, {int(frame['alarm'].sum())} over the threshold")


@app.command()
def ablate(
    dataset: Annotated[Path, typer.Argument(help="Dataset with all four paper modalities.")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for one result file per model.")] = Path("out/ablation"),
    protocols: Annotated[str, typer.Option(help="Comma-separated: trial, paper.")] = "trial,paper",
    conditions: Annotated[Optional[str], typer.Option(help="Comma-separated conditions; default: all in the data.")] = None,
    seed: Seed = 0,
    epochs: Annotated[int, typer.Option(help="Maximum epochs per model.")] = 20,
) -> None:
    """One model per sensor set (multimodal, F/T, RGB, depth, microphone) x condition x protocol."""
    from slipviz.evaluation.experiment import TrainConfig, ablate as run_ablation
    from slipviz.evaluation.report import SENSOR_SETS, result_filename, save_result

    protos = [p for p in protocols.split(",") if p]
    _check_protocols(protos)
    table = _load_table(dataset)
    known = sorted(set(table.condition.tolist()))
    conds = [c for c in (conditions or "").split(",") if c] or known
    unknown = [c for c in conds if c != "all" and c not in known]
    if unknown:
        raise SlipvizError(f"no rows of condition {unknown[0]!r} in {dataset}; it has {', '.join(known)} (or 'all')")
    lacking = [name for name, mods in SENSOR_SETS.items() if not set(mods) <= set(table.modalities)]
    if lacking:
        raise SlipvizError(f"{dataset} lacks the modalities of {', '.join(lacking)}; build it with all four paper sensors")
    out_dir.mkdir(parents=True, exist_ok=True)
    total = len(conds) * len(protos) * len(SENSOR_SETS)

    def keep(result) -> None:  # saved as soon as it exists: a later failure loses nothing finished
        save_result(result, out_dir / result_filename(result))

    with progress_bar("Ablation", total) as step:
        results = run_ablation(table, TrainConfig(seed=seed, max_epochs=epochs), conditions=conds, protocols=protos,
                               on_progress=step, on_result=keep)
    for result in results:
        _print_result(result)
    out.print(f"{len(results)} results in {out_dir}; `slipviz evaluate {out_dir}` writes the report")


@app.command()
def evaluate(
    results: Annotated[list[Path], typer.Argument(help="Result files (.npz) or folders of them (from ablate / train --result).")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Report folder.")] = Path("out/report"),
    rerun_out: Annotated[Optional[Path], typer.Option("--rerun", help="Also write the report as an .rrd for the viewer.")] = None,
) -> None:
    """Table II-shaped report (Markdown, CSV, JSON) with ROC, score-distribution and per-sensor figures."""
    from slipviz.evaluation.report import load_result, write_report

    files = []
    for p in results:
        files.extend(sorted(p.glob("*.npz")) if p.is_dir() else [p])
    if not files:
        raise SlipvizError(f"no result files in {', '.join(map(str, results))}; run `slipviz ablate` first")
    loaded = [load_result(f) for f in files]
    order = ["standing", "moving", "disturbance", "all"]
    found = list(dict.fromkeys(r.condition for r in loaded))
    conditions = [c for c in order if c in found] + [c for c in found if c not in order]
    paths = write_report(loaded, out_dir, conditions)
    out.print(paths["md"].read_text())
    if rerun_out:
        from slipviz.viz.report import log_report

        log_report(loaded, rerun_out)
        out.print(f"{rerun_out}: report for the viewer")
    out.print(f"report: {', '.join(str(p) for p in paths.values())}")
