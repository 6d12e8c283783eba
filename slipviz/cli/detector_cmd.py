"""Detector commands: dataset build, train, score, evaluate, ablate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.atomic import check_output_file
from slipviz.cli.app import (AddressOption, EngineOption, ProfileOption, WorkersOption, app, engine_of, err, out,
                             progress_bar, topic_profile)
from slipviz.errors import SlipvizError
from slipviz.model.defaults import DEFAULT_RECIPE, NAP_DEFAULTS, RECIPES, is_shrinkage

dataset_app = typer.Typer(help="Feature datasets built from recordings (cached).", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset", rich_help_panel="2. Detector")

DEFAULT_CACHE = Path(".slipviz/cache")

Paths = Annotated[list[Path], typer.Argument(help="Recordings: bags, ROS 2 bag folders, trial folders, or folders of them.")]
Seed = Annotated[int, typer.Option(min=0, max=2**32 - 1, help="Seed of the split, the network weights and training.")]
LabelsOpt = Annotated[Optional[Path], typer.Option("--labels", help="Label store (drop times, exclusions) to apply.")]


def label_overrides(path: Path | None) -> dict:
    """What a --labels store applies (nothing without one); a store that does not exist is one line."""
    if path is None:
        return {}
    from slipviz.labels.store import LabelStore

    return LabelStore.existing(path).overrides()


def _modalities(text: str | None) -> tuple[str, ...] | None:
    """--modalities: None when not given; given but naming none (``""``, ``","``) is a mistake, not "all of them"."""
    if text is None:
        return None
    from slipviz.features.modalities import REGISTERED, parse_modalities

    names = parse_modalities(text)
    if not names:
        raise SlipvizError(f"--modalities {text!r} names no modality; give some of {', '.join(s.name for s in REGISTERED)} "
                           "(comma-separated), or leave the option out for the default")
    return names


@dataset_app.command("build")
def dataset_build(
    paths: Paths,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Dataset file (.npz) to write.")] = Path("dataset.npz"),
    cache: Annotated[Path, typer.Option(help="Per-recording feature cache.")] = DEFAULT_CACHE,
    labels: LabelsOpt = None,
    modalities: Annotated[Optional[str], typer.Option(help="Comma-separated modalities; default: all the trials share.")] = None,
    ft: Annotated[str, typer.Option(help="F/T as the paper's 'weight' scalar or the full 6-axis 'wrench'.")] = "weight",
    frames: Annotated[Optional[Path], typer.Option(help="With an authors' table CSV: the folder holding its trial folders (PNG frames).")] = None,
    profile: ProfileOption = None,
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
    condition: Annotated[Optional[str], typer.Option("--condition", help="With authors' table CSVs: the condition of their rows (standing, moving or disturbance), which the CSV does not say.")] = None,
) -> None:
    """Decode recordings into 10 Hz features with labels; cached, so only changed recordings are decoded again.

    The authors' synchronised table CSVs (id, mfcc00.., cur_hand_weight, data_dir, now_timegap, label) are read as
    they are, several at once; --labels applies to them too. A recording that cannot be opened is skipped with a
    warning and counted in the summary when the others make a dataset (exit 0); none usable is an error (exit 2).
    """
    from slipviz.features.dataset import build_dataset

    check_output_file(out_path, "dataset", "dataset.npz")
    runner = engine_of(workers, engine, address)
    skipped: list[Path] = []
    with progress_bar("Features", None) as step:
        table = build_dataset(paths, cache_dir=cache, labels=label_overrides(labels), modalities=_modalities(modalities),
                              ft_mode=ft, frames_root=frames, profile=topic_profile(profile), on_progress=step,
                              engine=runner, condition=condition, on_skip=skipped.append)
    table.save(out_path)
    out.print(
        f"{out_path}: {len(table)} samples ({int(table.label.sum())} slip) from {len(table.trials())} trials, "
        f"modalities {', '.join(table.modalities)}, {len(table.excluded)} excluded"
        + (f"; {len(skipped)} recording(s) skipped as unusable (warned above)" if skipped else "")
    )


def _load_table(path: Path):
    from slipviz.features.dataset import FeatureTable

    return FeatureTable.load(path)


def _print_result(result) -> None:
    m = result.metrics()
    ev = result.events()
    events = (
        "events need whole trials (split by trial)" if ev is None else
        f"detected {ev['detected']}/{ev['trials']} trials, "
        + (f"median delay {ev['delay_median_s']:.2f} s, " if ev["detected"] else "no delay to report, ")
        + f"{ev['false_alarms_per_min']:.2f} false alarms/min"
    )
    out.print(
        f"{result.row_name} [{result.protocol} split, {result.condition}]: AUROC {m['auroc']:.4f}  "
        f"AUPRC(AP) {m['auprc_ap']:.4f}  AUPRC(trapezoid) {m['auprc_trapezoid']:.4f}  F1 {m['f1']:.4f}  | "
        f"every tick over the threshold: {events}",
        markup=False,
    )
    at = result.policy_events()
    if at is not None:
        by = (result.extra.get("policy") or {}).get("false_alarms_by")
        by = f" (by {', '.join(f'{name} {n}' for name, n in by.items())})" if by else ""
        out.print(f"  at the alarm policy ({at['policy']}): {policy_line(at)}{by}", markup=False, soft_wrap=True)
    ceiling = result.detection_at_budget(1.0)
    if ceiling is not None:
        out.print(f"  {ceiling_line(ceiling)}", markup=False)


def ceiling_line(ceiling: dict) -> str:
    """The detection rate at 1 false alarm per minute, with a policy chosen on the test trials (an upper bound)."""
    return (f"ceiling at <= 1 false alarm/min (policy chosen on the test trials themselves): {ceiling['detected']}/"
            f"{ceiling['drops']} drops detected within 0.5 s")


def policy_line(at: dict) -> str:
    """Events at an alarm policy in words (false alarms = alarm onsets of normal operation)."""
    delay = (f"median delay {at['delay_median_s']:.2f} s (p90 {at['delay_p90_s']:.2f} s)" if at["detected"]
             else "no delay to report")
    return (f"{at['detected']}/{at['drops']} drops detected within 0.5 s, {delay}, "
            f"{at['false_alarms_per_min']:.2f} false alarms per minute over "
            f"{at['normal_min']:.1f} min of normal operation")


def _check_protocols(protocols) -> None:
    from slipviz.evaluation.split import PROTOCOLS

    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise SlipvizError(f"unknown split protocol {bad[0]!r}; use one of {', '.join(PROTOCOLS)}")


def _check_precision(precision: str) -> None:
    from slipviz.model.nap import INFERENCE_DTYPES

    if precision not in INFERENCE_DTYPES:
        raise SlipvizError(f"--precision {precision!r} is not one of {', '.join(INFERENCE_DTYPES)}; float32 is exact, "
                           "int8 / float16 (one frame) and bfloat16 (batches) are faster approximations")


def _check_training(epochs: int, patience: int | None = None, quantile: float | None = None) -> None:
    """Training options checked with their names, before any work (the model's own check names its fields)."""
    if epochs < 1:
        raise SlipvizError(f"--epochs {epochs}: train for at least 1 epoch")
    if patience is not None and patience < 1:
        raise SlipvizError(f"--patience {patience}: must be at least 1 epoch")
    if quantile is not None and not 0 < quantile < 1:
        raise SlipvizError(f"--quantile {quantile:g} must lie strictly between 0 and 1 (0.9 is the paper's)")


def _hidden_layer_sizes(text: str | None) -> tuple[int, ...] | None:
    """'512,256,64' -> (512, 256, 64); one clear line for anything else."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        sizes = tuple(int(p) for p in parts)
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise SlipvizError(f"--hidden-layer-sizes {text!r}: give comma-separated positive widths, e.g. 512,256,64 "
                           "(the last one is the bottleneck)")
    return sizes


def _auto_or_number(text: str) -> float | str:
    """'auto', else the number written (NaN when it is none)."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        return float("nan")


def _nap_shrinkage(text: str) -> float | str:
    """'auto' or a number >= 0."""
    value = _auto_or_number(text)
    if is_shrinkage(value):  # the model's own rule, said here before the dataset is read
        return value
    raise SlipvizError(f"--nap-shrinkage {text!r}: give 'auto' or a number >= 0 (0 is the paper's NAP)")


def _bottleneck(text: str | None) -> int | float | None:
    """'auto' (shrink from the input), an integer width, or a ratio in (0, 1) of the input width."""
    if text is None:
        return None
    value = _auto_or_number(text)
    if value == "auto":
        return value
    if value.is_integer() and value >= 1:
        return int(value)
    if 0 < value < 1:
        return value
    raise SlipvizError(f"--bottleneck {text!r}: give 'auto', a positive integer width or a ratio in (0, 1) of the input width")


def _check_fusion(fusion: str, choices) -> None:
    if fusion not in choices:
        raise SlipvizError(f"--fusion {fusion!r}: use one of {', '.join(choices)}")


def _check_recipe(recipe: str, batch_size: int | None, lr: float | None) -> None:
    if recipe not in RECIPES:
        raise SlipvizError(f"--recipe {recipe!r}: use one of {', '.join(RECIPES)}")
    if batch_size is not None and batch_size < 2:
        raise SlipvizError(f"--batch-size {batch_size}: BatchNorm needs at least 2 rows per batch")
    if lr is not None and not lr > 0:
        raise SlipvizError(f"--lr {lr:g}: the learning rate must be positive (1e-3 is the paper's)")


def _recipe_help() -> str:
    def shown(key, value):
        return "auto" if key == "bottleneck" and value is None else value

    return "; ".join(f"{name}: " + ", ".join(f"{k} {shown(k, v)}" for k, v in values.items()
                                             if v is not None or k == "bottleneck")
                     for name, values in RECIPES.items())


@app.command(rich_help_panel="2. Detector")
def train(
    dataset: Annotated[Path, typer.Argument(help="Dataset built with `slipviz dataset build`.")],
    model_out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write; an existing one is replaced only with --force.")] = Path("model.slipviz"),
    modalities: Annotated[Optional[str], typer.Option(help="Comma-separated subset of the dataset's modalities.")] = None,
    protocol: Annotated[str, typer.Option(help="'trial' (honest, default) or 'paper' (per-sample split).")] = "trial",
    condition: Annotated[str, typer.Option(help="Train and test on one condition, or 'all'.")] = "all",
    seed: Seed = 0,
    recipe: Annotated[str, typer.Option(help=f"Training recipe; the options below override it. {_recipe_help()}.")] = DEFAULT_RECIPE,
    epochs: Annotated[Optional[int], typer.Option(help="Maximum epochs (default: the recipe's).")] = None,
    patience: Annotated[Optional[int], typer.Option(help="Stop after this many epochs without validation improvement (default: the recipe's).")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Rows per gradient step (default: the recipe's; the paper's 7000 is one step per epoch on small sets).")] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", help="Adam learning rate (default: the recipe's).")] = None,
    bottleneck: Annotated[Optional[str], typer.Option(help="Bottleneck width: an integer, a ratio in (0, 1) of the input width, or 'auto' (shrinks from the input); default: the recipe's.")] = None,
    nap_shrinkage: Annotated[Optional[str], typer.Option("--nap-shrinkage", help="NAP whitening shrinkage: 'auto' (the smallest that makes held-out normal rows score like training rows; 0 wherever the training rows suffice), or a number >= 0 added, times the mean variance, to every variance (0 = the paper's NAP); default: the recipe's.")] = None,
    hidden_layer_sizes: Annotated[Optional[str], typer.Option("--hidden-layer-sizes", help="Explicit encoder widths after the input, e.g. 512,256,64 (the last is the bottleneck; the decoder mirrors them); overrides --bottleneck.")] = None,
    quantile: Annotated[float, typer.Option(help="Threshold = this quantile of validation NAP scores.")] = NAP_DEFAULTS['threshold_quantile'],
    result_out: Annotated[Optional[Path], typer.Option("--result", help="Also save the test scores (.npz) for `evaluate`.")] = None,
    fusion: Annotated[str, typer.Option(help="'early' (the paper: one detector on all sensors) or 'late' (one per sensor and the early one, each calibrated on validation, combined by a rule chosen on the validation trials).")] = "early",
    context_lag: Annotated[Optional[int], typer.Option("--context-lag", help="With --fusion late: a member on F/T relative to its mean over the previous N ticks (5 = 0.5 s; causal, the same online), kept by the rule when the validation trials say it helps. Needs --protocol trial.")] = None,
    precision: Annotated[str, typer.Option("--precision", help="Scoring precision, saved in the model: float32 (exact, default); int8 or float16 (a quarter / half the weight bytes, faster per frame on the robot) or bfloat16 (batches), opt-in approximations. NAP statistics, threshold and alarm policy are fitted on that precision's scores; the autoencoder trains in float32 either way.")] = NAP_DEFAULTS["inference_dtype"],
    detector_kind: Annotated[str, typer.Option("--detector", help="'paper' (the unsupervised NAP, default; --fusion says early or late), 'learned' (gradient-boosted trees on the last 1 s of every sensor and its median over the trial so far, trained on the training trials' labelled drops) or 'hybrid' (the paper's NAP members + the learned one, late-fused by a rule the validation trials choose that always keeps a NAP channel, so a drop of a kind nobody labelled still fires). learned and hybrid need labelled drops and --protocol trial; validation trials tune, test trials are never seen.")] = "paper",
    novelty_share: Annotated[float, typer.Option("--novelty-share", help="With --detector hybrid: the share of the alarm policy's false-alarm rate kept for the NAP channel (the rest goes to the learned one).")] = 0.25,
    policy_folds: Annotated[Optional[int], typer.Option("--policy-folds", help="Tune the alarm policy on out-of-fold scores of every training and validation trial, each scored by a model fitted without it in FOLDS folds (FOLDS extra fits; 0: on the validation trials alone). Default: 4 for --detector learned / hybrid with at least 40 training and validation trials, else 0. Measured on the real tables: fewer splits over the false-alarm budget, about the same drops; on a small set (the demo's 17 trials) the fold models are weaker and the policy too cautious.", min=0, show_default=False)] = None,
    drift_cut: Annotated[Optional[float], typer.Option("--drift-cut", help="With --detector learned / hybrid: leave out the window features whose normal level tells the training trials' recording periods apart (the trials in recording order, 4 periods of at least 25 trials; fewer training trials: nothing is left out) by more than this share of their variance and by more than chance: they follow the microphone, the room or a sensor's drift, not the drop, and a new session meets them elsewhere. 0 keeps every feature.", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing -o model file; the old one, with its threshold history and alarm policy, is kept as FILE.prev (its thresholds are on its own network's scale, so they are not copied into the new model).")] = False,
) -> None:
    """Train a detector (the paper's autoencoder on normal rows, or one that learns from labelled drops), set its
    threshold and alarm policy on the validation trials, report test metrics.

    An existing model file is replaced only with --force, and kept as FILE.prev (replacing an older .prev).
    """
    from slipviz.evaluation.experiment import DETECTORS, FUSIONS, TrainConfig, run
    from slipviz.evaluation.report import MODEL_FIX, save_result, warn_silent_policies
    from slipviz.model.io import check_replace, keep_previous

    _check_protocols([protocol])
    _check_fusion(fusion, FUSIONS)
    if detector_kind not in DETECTORS:
        raise SlipvizError(f"--detector {detector_kind!r}: use one of {', '.join(DETECTORS)}")
    _check_training(epochs=1 if epochs is None else epochs, patience=patience, quantile=quantile)
    _check_recipe(recipe, batch_size, lr)
    _check_precision(precision)
    if detector_kind == "learned" and precision != "float32":
        raise SlipvizError(f"--precision {precision}: a learned detector's trees have no precision to choose (only NAP "
                           "members do: --detector hybrid or paper); leave --precision out")
    learned = {}
    if drift_cut is not None:
        if detector_kind == "paper":
            raise SlipvizError(f"--drift-cut {drift_cut:g}: only a detector that learns from labels has window features "
                               "to leave out; add --detector learned or hybrid, or leave --drift-cut out")
        from slipviz.model.learned import check_drift_cut

        check_drift_cut(drift_cut, "--drift-cut")
        learned["drift_cut"] = drift_cut
    sizes, width = _hidden_layer_sizes(hidden_layer_sizes), _bottleneck(bottleneck)
    shrinkage = None if nap_shrinkage is None else _nap_shrinkage(nap_shrinkage)
    check_output_file(model_out, "model", "model.slipviz")
    if not dataset.exists():  # before the refusal below: a mistyped dataset is the mistake to name, not the model there
        _load_table(dataset)
    check_replace(model_out, force)
    if result_out:
        check_output_file(result_out, "result", "result.npz")
    extra = {} if width is None else {"bottleneck": None if width == "auto" else width}
    if shrinkage is not None:
        extra["nap_shrinkage"] = shrinkage
    if precision != "float32":
        extra["inference_dtype"] = precision
    config = TrainConfig(seed=seed, protocol=protocol, recipe=recipe, max_epochs=epochs, patience=patience,
                         batch_size=batch_size, lr=lr, hidden_layer_sizes=sizes, threshold_quantile=quantile, fusion=fusion,
                         context_lag=context_lag, extra=extra, detector=detector_kind,
                         novelty_share=novelty_share, policy_folds=policy_folds, learned=learned)  # checked before the dataset is read
    table = _load_table(dataset)
    detector, result, _ = run(table, config, _modalities(modalities), condition, verbose=True)
    previous = keep_previous(model_out)
    detector.save(model_out)
    if previous is not None:
        out.print(f"{model_out}: replaced; the previous model, with its threshold history, is kept as {previous}",
                  markup=False, soft_wrap=True)
    training = result.extra["training"]
    if detector.kind_ == "learned":
        out.print(f"{model_out}: learned detector, threshold {detector.threshold_:.4g}", markup=False)
    else:
        out.print(f"{model_out}: threshold {detector.threshold_:.4g}; {training['epochs']} epoch(s), {training['steps']} "
                  f"gradient steps ({training['steps_per_epoch']} per epoch), kept epoch {training['best_epoch']}", markup=False)
        out.print(f"  {training['whitening']}", markup=False)
    if "learned_line" in training:
        out.print(f"  {training['learned_line']}", markup=False)
    if "rule" in training:
        out.print(f"  late fusion: {training['rule']}", markup=False)
    if "recalibration" in training:
        out.print(f"  {training['recalibration']}", markup=False, soft_wrap=True)
    if "nap_channel" in result.extra:
        out.print(f"  {result.extra['nap_channel']['line']}", markup=False, soft_wrap=True)
    if training["warning"]:
        err.print(f"warning: {training['warning']}", markup=False, soft_wrap=True)
    _print_result(result)
    warn_silent_policies([result], model_out, MODEL_FIX)
    if result_out:
        save_result(result, result_out)


@app.command(rich_help_panel="2. Detector")
def score(
    model: Annotated[Path, typer.Argument(help="Model file.")],
    dataset: Annotated[Path, typer.Argument(help="Dataset (.npz) to score.")],
    out_path: Annotated[str, typer.Option("--out", "-o", help="Per-frame scores: .csv, .parquet, or a folder (DIR/) of Parquet partitions; a split column says which rows the model trained on (train), tuned on (validation), never saw (test) or left out (unused: with --protocol paper, slip rows outside its test rows; split by trial, each row is in its trial's part); other: another condition than the model's; unknown: the model's split cannot be rebuilt on this dataset (another dataset, or a model without its training context).")] = "scores.csv",
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
) -> None:
    """Score every frame of a dataset: NAP, SAP, reconstruction error and the alarm (each trial on its own, on all cores).

    Times: stamp_ns is each 10 Hz tick's ROS stamp; t_s counts from the trial's first tick (up to 0.1 s after the
    recording starts), t_drop_s from the drop. To label a drop seen here exactly, give its stamp:
    `slipviz label set TRIAL --stamp STAMP_NS` (--drop-at counts from the recording start).
    """
    from slipviz.evaluation.scores import check_scores_path, is_parquet_folder, score_table, write_scores
    from slipviz.evaluation.unseen import outside_trained_range
    from slipviz.model.contract import load_model

    if not is_parquet_folder(out_path):
        check_scores_path(check_output_file(out_path, "scores", "scores.csv"))
    runner = engine_of(workers, engine, address)
    detector = load_model(model)
    table = _load_table(dataset)
    with progress_bar("Scoring", None) as step:
        frame = score_table(detector, table, engine=runner, on_progress=step, model_path=model, source=str(dataset))
    files = write_scores(frame, out_path)
    outside_trained_range(detector, table, dataset)  # an unlabelled session has no false alarms counted to say so
    where = out_path if len(files) == 1 else f"{out_path} ({len(files)} Parquet partitions)"
    out.print(f"{where}: {len(frame['nap'])} frames, {int(frame['alarm'].sum())} over the threshold, "
              f"{int(frame['policy_alarm'].sum())} alarm(s) of the stored policy ({detector.policy.describe()})")


@app.command(rich_help_panel="2. Detector")
def ablate(
    dataset: Annotated[Path, typer.Argument(help="Dataset (.npz); every sensor set its modalities allow is trained.")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for one result file per model.")] = Path("out/ablation"),
    protocols: Annotated[str, typer.Option(help="Comma-separated: trial, paper.")] = "trial,paper",
    conditions: Annotated[Optional[str], typer.Option(help="Comma-separated conditions; default: all in the data.")] = None,
    seed: Seed = 0,
    epochs: Annotated[int, typer.Option(help="Maximum epochs per model.")] = NAP_DEFAULTS['max_epochs'],
    fusion: Annotated[str, typer.Option(help="'early' (the paper: one detector per sensor set), 'late' (per-sensor "
                                             "detectors and the early one, combined by a rule chosen on validation, for "
                                             "the sets of several sensors) or 'both', side by side in the report.")] = "early",
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
) -> None:
    """One model per sensor set (multimodal, F/T, RGB, depth, microphone) x condition x protocol, trained in parallel."""
    from slipviz.evaluation.experiment import ABLATION_FUSIONS, TrainConfig, ablate_to, ablation_jobs, ablation_plan
    from slipviz.evaluation.report import warn_silent_policies

    _check_training(epochs=epochs)
    _check_fusion(fusion, tuple(ABLATION_FUSIONS))
    table = _load_table(dataset)
    conds = [c for c in (conditions or "").split(",") if c] or None
    protos = [p for p in protocols.split(",") if p]
    sets, conds, protos = ablation_plan(table, None, conds, protos)  # one line before any training
    config = TrainConfig(seed=seed, max_epochs=epochs)
    n_models = len(ablation_jobs(config, sets, conds, protos, fusion))
    runner = engine_of(workers, engine, address)
    with progress_bar("Ablation", n_models) as step:
        results = ablate_to(out_dir, table, config, sensor_sets=sets, conditions=conds, protocols=protos,
                            on_progress=step, engine=runner, fusions=fusion)
    for result in results:
        _print_result(result)
    warn_silent_policies(results, out_dir)
    out.print(f"{len(results)} results in {out_dir}; `slipviz evaluate {out_dir}` writes the report")


@app.command(rich_help_panel="2. Detector")
def evaluate(
    results: Annotated[list[Path], typer.Argument(help="Result files (.npz) or folders of them (from ablate / train --result); with --model, datasets (.npz) the model never saw.")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Report folder.")] = Path("out/report"),
    rerun_out: Annotated[Optional[Path], typer.Option("--rerun", help="Also write the report as an .rrd for the viewer.")] = None,
    model: Annotated[Optional[Path], typer.Option("--model", help="A trained model judged on the datasets given (a new session, a new robot day): its own threshold and alarm policy, nothing refitted; trials it trained or was tuned on are left out and named.")] = None,
    result_out: Annotated[Optional[Path], typer.Option("--result", help="With --model: also save the scores (.npz) for a report.")] = None,
) -> None:
    """Table II-shaped report (Markdown, CSV, JSON) with ROC, score-distribution and per-sensor figures; or, with
    --model, a trained model's figures on datasets it never saw."""
    if model is not None:
        _evaluate_model(model, results, result_out)
        return
    from slipviz.atomic import check_output_folder
    from slipviz.evaluation.report import evaluate_results

    check_output_folder(out_dir, "report")  # before the results are read: a file or a read-only folder at -o
    rerun_file = None
    if rerun_out is not None:
        from slipviz.viz.output import RerunOutput

        rerun_file = RerunOutput.choose(save=rerun_out, allowed=("file",)).path  # checked before the report is built
    loaded, paths = evaluate_results(results, out_dir)
    out.print(paths["md"].read_text())
    if rerun_out:
        from slipviz.viz.report import log_report

        log_report(loaded, rerun_file)
        out.print(f"{rerun_out}: report for the viewer")
    out.print(f"report: {', '.join(str(p) for p in paths.values())}")


def _evaluate_model(model: Path, datasets: list[Path], result_out: Path | None) -> None:
    """`evaluate --model`: each dataset scored whole by the model, its figures at the stored policy."""
    from slipviz.evaluation.report import save_result
    from slipviz.evaluation.unseen import evaluate_model
    from slipviz.features.dataset import concat_tables, refuse_shared_trials
    from slipviz.model.contract import load_model

    if result_out:
        check_output_file(result_out, "result", "result.npz")
    detector = load_model(model)
    tables = [_load_table(path) for path in datasets]
    fitted = [t.for_model(detector, str(path)) for t, path in zip(tables, datasets)]  # each named before they join
    refuse_shared_trials(fitted, datasets, "give each dataset once (a trial twice would count its drops and minutes twice)")
    table = fitted[0] if len(fitted) == 1 else concat_tables(fitted)
    result = evaluate_model(detector, table, source=", ".join(map(str, datasets)))
    ev = result.extra["evaluation"]
    out.print(f"{model} ({detector.kind_} detector) on {ev['trials']} unseen trial(s) of {ev['source']}:", markup=False)
    _print_result(result)
    conditions = sorted(set(result.row_condition.tolist()))
    if len(conditions) > 1:
        for condition in conditions:
            at = result.policy_events(condition)
            m = result.metrics(result.row_condition == condition)
            if at is not None:
                out.print(f"  {condition:12s} AUROC {m['auroc']:.3f} | at the policy: {policy_line(at)}", markup=False)
    if result_out:
        save_result(result, result_out)
        out.print(f"{result_out}: scores for `slipviz evaluate`", markup=False)
