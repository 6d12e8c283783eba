"""Does the learned scorer carry over to a real session it never saw? A quick stand-in, with ways to help it.

    PYTHONPATH=. python benchmarks/session_transfer.py [--variants default,half-features] [--seeds 0,1]
        [--fraction 0.6] [--root ../shared/real/hsr_yoo2021]

Each of the authors' tables held out in turn. `LearnedDetector` (F/T + microphone, its default windows and
trees) is fitted on a seeded ``--fraction`` of the other tables' trials (0.6: the share `slipviz train`'s split
trains on), its alarm policy tuned as `train` tunes a learned detector's (tail estimate, margin 0.5, <= 1 false
alarm a minute) on 4-fold out-of-fold scores of those trials, then applied to every trial of the held-out table.
No validation split and no NAP members: minutes per variant where `unseen_sessions.py` takes tens, to choose what
is worth measuring there. Printed per held-out table: frame AUROC, drops within 0.5 s and false alarms per minute
at the policy, the ceiling (the best policy chosen on that table itself). VARIANT:

* ``default``: the library's learned detector; since 2026-12-25 it leaves out the window features whose normal
  level tells the training trials' recording periods apart (``drift_cut`` 0.05: the trials in recording order cut
  into 4 periods, `evaluation.split.recording_periods`; the microphone's levels and spreads, at times the load's);
* ``no-drift-cut``: every window feature kept (``drift_cut`` 0), the default before; every variant below changes
  one thing on it, so the figures measured before reproduce:
* ``half-features``: each split of the trees among a seeded half of the features (``max_features`` 0.5);
* ``regularised``: 15 leaves, at least 80 rows a leaf, L2 1;
* ``bagging``: half-features, the held-out scores averaged over the final and the four fold models;
* ``session-folds``: the policy tuned on leave-one-session-out scores (each training table scored by a model
  fitted on the others) instead of the 4 folds;
* ``relative-only``: the window features without each value's level now (its "now" column set to 0, so no
  split uses it): only changes, spreads and distances from the window's mean and the trial's median, which a
  session whose load or microphone level sits elsewhere does not move;
* ``gain-augmented``: the training trials twice more, each copy of a trial with its own seeded microphone gain
  (MFCC 0 shifted by sqrt(128) x U(-8, 8) dB: 128 mel bands, orthonormal DCT) and F/T gain (x e^U(-ln 1.4, ln 1.4)),
  so the trees meet sessions whose microphone or load sits elsewhere; the policy tuned on unaugmented rows;
* ``session-quantile``: half-features, each held-out score less (its session's running 0.9 quantile of the
  scores before it, until the trial's first alarm - the same quantile of the out-of-fold normal scores),
  weighted in over the session's first 3000 ticks.

Not a test; skips when the tables are absent; writes nothing derived from them. Figures:
docs/learning-from-labels.md, "Half the features at each split, and other ways to carry over".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learned_variants import ON_DEFAULT  # noqa: E402
from real_tables import ROOT, authors_tables, pooled  # noqa: E402

from slipviz.evaluation.policy import Episodes, detection_at_budget, tune  # noqa: E402
from slipviz.evaluation.split import recording_periods  # noqa: E402
from slipviz.features.dataset import FeatureTable  # noqa: E402
from slipviz.features.windows import features_per_value  # noqa: E402
from slipviz.model.learned import LearnedDetector  # noqa: E402

SENSORS = ("ft", "mic")
HALF = ON_DEFAULT["half-features"]  # the same setting learned_variants.py measures in the library
SETTINGS = {"half-features": HALF, "bagging": HALF, "session-quantile": HALF,
            "regularised": {"max_leaf_nodes": 15, "min_samples_leaf": 80, "l2_regularization": 1.0}}
VARIANTS = ("default", "half-features", "regularised", "bagging", "session-folds", "session-quantile", "relative-only",
            "gain-augmented", "no-drift-cut")
#: gain-augmented: copies of each training trial, the microphone gain range (dB) and the F/T gain factor's bound
COPIES, MIC_DB, FT_GAIN = 2, 8.0, 1.4
C0_PER_DB = np.sqrt(128)  # MFCC 0 moves by sqrt(n_mels) per dB of gain (orthonormal DCT of the dB mel bands)
FOLDS = 4


class RelativeOnly(LearnedDetector):
    """The learned detector without the level of any value now (its "now" window columns are 0)."""

    def windows(self, features, trial_id, name="features", given=None) -> np.ndarray:
        X = super().windows(features, trial_id, name, given).copy()
        start = 0
        for values in self._values(features, name, given).values():
            width = int(np.prod(np.asarray(values).shape[1:]))
            X[:, start:start + width] = 0.0  # the "now" group comes first in each modality's block
            start += width * features_per_value(self.median_ticks)
        return X


def gain_augmented(sub: FeatureTable, seed: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """The rows of sub and COPIES more, each trial of a copy under its own microphone and F/T gain."""
    rng = np.random.default_rng(seed + 1234)
    ids = sub.trial_id.astype(str)
    ft, mic = np.asarray(sub.features["ft"], float), np.asarray(sub.features["mic"], float)
    fts, mics, labels, trial_ids = [ft], [mic], [sub.label], [ids]
    for copy in range(COPIES):
        ft_gain, mic_shift = np.ones(len(ids)), np.zeros(len(ids))
        for trial in dict.fromkeys(ids.tolist()):
            rows = ids == trial
            ft_gain[rows] = np.exp(rng.uniform(-np.log(FT_GAIN), np.log(FT_GAIN)))
            mic_shift[rows] = C0_PER_DB * rng.uniform(-MIC_DB, MIC_DB)
        shifted = mic.copy()
        shifted[:, 0] += mic_shift
        fts.append(ft * ft_gain.reshape((-1,) + (1,) * (ft.ndim - 1)))
        mics.append(shifted)
        labels.append(sub.label)
        trial_ids.append(np.char.add(ids, f"~gain{copy}"))
    return {"ft": np.concatenate(fts), "mic": np.concatenate(mics)}, np.concatenate(labels), np.concatenate(trial_ids)


def fitted(table: FeatureTable, rows: np.ndarray, variant: str, seed: int) -> LearnedDetector:
    sub = table.select(rows & ((table.label == 0) | (table.label == 1)))
    kind = RelativeOnly if variant == "relative-only" else LearnedDetector
    settings = {} if variant == "default" else {"drift_cut": 0.0, **SETTINGS.get(variant, {})}
    detector = kind(SENSORS, seed=seed, **settings)
    if variant == "gain-augmented":
        features, label, trial_id = gain_augmented(sub, seed)
        return detector.fit(features, label, trial_id=trial_id)
    return detector.fit({m: sub.features[m] for m in SENSORS}, sub.label, trial_id=sub.trial_id,
                        periods=recording_periods(sub.trial_id, sub.stamp_ns))


def scores(detector: LearnedDetector, table: FeatureTable, rows: np.ndarray | None = None) -> np.ndarray:
    sub = table if rows is None else table.select(rows)
    return detector.score_samples({m: sub.features[m] for m in SENSORS}, trial_id=sub.trial_id)


def session_shifted(score: np.ndarray, table: FeatureTable, reference: float, threshold: float,
                    level: float = 0.9, ramp: int = 3000, first: int = 300) -> np.ndarray:
    """The scores less (the session's running ``level`` quantile of the scores before them - ``reference``),
    trials in time order; a trial's rows from its first alarm on do not enter the quantile."""
    out, seen = score.copy(), []
    for trial in sorted(dict.fromkeys(table.trial_id.tolist())):
        alarmed = False
        for row in np.flatnonzero(table.trial_id == trial):
            weight = min(1.0, len(seen) / ramp) if len(seen) >= first else 0.0
            if weight:
                out[row] = score[row] - weight * (np.quantile(seen, level) - reference)
            alarmed = alarmed or out[row] > threshold
            if not alarmed:
                seen.append(score[row])
    return out


def held_out(tables: dict[str, FeatureTable], held: str, variant: str, seed: int, fraction: float) -> str:
    names = [n for n in tables if n != held]
    train = pooled([tables[n] for n in names])  # trial ids "i:..." by position in names
    trials = np.array(list(dict.fromkeys(train.trial_id.tolist())))
    rng = np.random.default_rng(seed + 11)
    kept = rng.permutation(trials)[: int(round(fraction * len(trials)))]
    fold_of = {t: i % FOLDS for i, t in enumerate(rng.permutation(kept))}
    fold = np.array([fold_of.get(t, -1) for t in train.trial_id])
    model = fitted(train, fold >= 0, variant, seed)
    if variant == "session-folds":
        session = np.array([t.split(":", 1)[0] for t in train.trial_id])
        fold = np.where(fold >= 0, session.astype(int), -1)
    oof, models = np.full(len(train), np.nan), []
    for f in np.unique(fold[fold >= 0]):
        models.append(fitted(train, (fold >= 0) & (fold != f), variant, seed))
        oof[fold == f] = scores(models[-1], train, fold == f)
    seen = fold >= 0
    policy = tune(oof[seen], train.trial_id[seen], train.t_drop_s[seen], 1.0, estimate="tail", margin=0.5).policy
    table = tables[held]
    score = scores(model, table)
    if variant == "bagging":
        score = (score + sum(scores(m, table) for m in models)) / (1 + len(models))
    if variant == "session-quantile":
        normal = seen & (train.label == 0)
        score = session_shifted(score, table, float(np.quantile(oof[normal], 0.9)), policy.threshold)
    usable = (table.label == 0) | (table.label == 1)
    auroc = roc_auc_score(table.label[usable] == 1, score[usable])
    at = Episodes(table.trial_id, table.t_drop_s).count(policy.alarms(score, table.trial_id))
    ceiling = detection_at_budget(score, table.trial_id, table.t_drop_s, 1.0)
    return (f"{variant:16s} {seed:4d} {held:10s} {auroc:6.3f} {at.detection_rate:7.1%} {at.false_alarms_per_min:6.2f} "
            f"{ceiling.detection_rate:7.1%}  {policy.describe()}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--variants", default="default,half-features")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--fraction", type=float, default=0.6, help="share of the other tables' trials trained on")
    args = parser.parse_args()
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        print(f"unknown variant(s) {', '.join(unknown)}; use {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    tables = authors_tables(args.root, 3)
    if tables is None:
        return 0
    print(f"{'variant':16s} {'seed':4s} {'held out':10s} {'AUROC':>6s} {'det.5s':>7s} {'FA/min':>6s} {'@1FA':>7s}  policy",
          flush=True)
    for variant in variants:
        for seed in map(int, args.seeds.split(",")):
            for held in tables:
                print(held_out(tables, held, variant, seed, args.fraction), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
