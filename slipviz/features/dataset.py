"""Datasets: features of many recordings, cached on disk, labels applied last.

Decoding bags is the slow part, so each recording's full-grid features are
cached under a key made of the recording's files (names, sizes, mtimes) and the
feature version. Labels (drop times, exclusions) are applied when the table is
assembled: a relabel never decodes a bag again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from slipviz.features.extract import TrialFeatures, extract_trial
from slipviz.features.modalities import (
    ALL_MODALITIES,
    FT_MODES,
    PAPER_MODALITIES,
    default_dataset_modalities,
    modality,
    ordered,
)
from slipviz.features.sync import ABNORMAL_WINDOW_NS, slip_labels
from slipviz.errors import RecordingError, SlipvizError, parse_json_object, warn
from slipviz.recordings.types import TrialLabel, TrialMeta, effective_drop, stamp_at
from slipviz.atomic import atomic_write_bytes
from slipviz.engine import Engine, run_tasks

FEATURES_VERSION = 4  # 2: stale after 150 ms instead of 100 ms; 3: MFCC mel products on one BLAS thread (same bits on any worker or node); 4: the grid starts one MFCC window after the audio does (no zero-filled first window)


class DatasetError(SlipvizError):
    pass


# ---------------------------------------------------------------- cache


def recording_fingerprint(path: Path, profile=None) -> str:
    """Changes whenever a file of the recording changes (name, size, mtime), or the topic profile does."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    # the modality table is part of the key: a newly registered modality is extracted on the next build
    h = hashlib.sha1(f"v{FEATURES_VERSION}|{profile!r}|{','.join(ALL_MODALITIES)}".encode())
    for f in files:
        st = f.stat()
        h.update(f"{f.relative_to(path.parent)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:20]




def save_npz(path: Path, arrays: dict[str, np.ndarray], header: dict) -> None:
    """Arrays plus a JSON header in one .npz, written atomically; read back without pickle (load_npz)."""
    import io

    buf = io.BytesIO()
    np.savez(buf, __header__=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    atomic_write_bytes(path, buf.getvalue())


#: the most an .npz member may expand beyond the file's own size (slipviz writes them uncompressed)
NPZ_EXPANSION = 4
NPZ_SLACK_BYTES = 64 * 2**20


def check_npz(path: Path) -> None:
    """ValueError unless every member of the .npz is a plain array whose size its bytes can back.

    Each member's .npy header is read (a few bytes) before anything is allocated: a
    66 MB file claiming a 4 GB array, object arrays (pickles) and compression
    bombs are refused without ever being loaded.
    """
    import zipfile

    limit = NPZ_EXPANSION * Path(path).stat().st_size + NPZ_SLACK_BYTES
    total = 0
    with zipfile.ZipFile(path) as archive:
        members = archive.infolist()
        if len(members) > 10_000:
            raise ValueError(f"{len(members)} members")
        for info in members:
            if not info.filename.endswith(".npy"):
                raise ValueError(f"member {info.filename[:60]!r} is not an array")
            with archive.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                elif version in ((2, 0), (3, 0)):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                else:
                    raise ValueError(f"member {info.filename[:60]!r} has .npy version {version}")
            if dtype.hasobject:
                raise ValueError(f"member {info.filename[:60]!r} holds Python objects")
            count = 1
            for d in shape:
                count *= int(d)
            nbytes = count * dtype.itemsize
            total += nbytes
            if nbytes > info.file_size or total > limit:
                raise ValueError(f"member {info.filename[:60]!r} claims {nbytes} bytes, more than the file holds")


def load_npz(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, header) of an .npz written by save_npz; ValueError (or OSError) for anything else."""
    check_npz(path)
    with np.load(path, allow_pickle=False) as data:
        if "__header__" not in data.files:
            raise ValueError("no slipviz header")
        raw = data["__header__"]
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError("the header is not a byte string")
        header = parse_json_object(raw.tobytes())
        arrays = {k: data[k] for k in data.files if k != "__header__"}
    return arrays, header


class FeatureCache:
    """One .npz per recording under `root`, keyed by its fingerprint."""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    def _file(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def get(self, key: str) -> TrialFeatures | None:
        path = self._file(key)
        if not path.exists():
            return None
        try:
            arrays, header = load_npz(path)
            if header.get("version") != FEATURES_VERSION or not isinstance(header.get("meta"), dict):
                raise ValueError("foreign cache entry")
            meta = TrialMeta(**header["meta"])
            ticks = arrays["ticks_ns"]
            stale = {k[len("stale__") :]: v for k, v in arrays.items() if k.startswith("stale__")}
            data = {k: v for k, v in arrays.items() if not k.startswith("stale__") and k != "ticks_ns"}
            if ticks.dtype != np.int64 or ticks.ndim != 1 or not isinstance(meta.trial_id, str) or any(
                a.ndim < 1 or len(a) != len(ticks) for a in (*data.values(), *stale.values())
            ):
                raise ValueError("arrays of the cache entry disagree")
            return TrialFeatures(meta=meta, ticks_ns=ticks, arrays=data, stale=stale)
        except Exception:  # a damaged or foreign cache entry is only a cache miss
            path.unlink(missing_ok=True)
            return None

    def put(self, key: str, trial: TrialFeatures) -> None:
        arrays = dict(trial.arrays)
        arrays["ticks_ns"] = trial.ticks_ns
        arrays.update({f"stale__{k}": v for k, v in trial.stale.items()})
        try:
            save_npz(self._file(key), arrays, {"meta": dataclasses.asdict(trial.meta), "version": FEATURES_VERSION})
        except OSError as exc:  # a cache that cannot be written only costs speed
            warn(self.root, f"feature cache not written ({exc.strerror or exc})", "check the folder's permissions and free space")


def _extract_one(job: tuple) -> tuple[TrialFeatures | None, tuple[str, str, str] | None]:
    """One recording's features: (trial, None) or (None, (problem, fix, line)); job = (path, profile, cache_dir, key).

    Runs in a worker process (or on a Ray node) too: it writes its own cache
    entry (atomically, so two workers or two nodes producing one entry cannot
    corrupt it); the reader's warnings reach the caller through the engine as
    the same one-line warnings a serial build prints.
    """
    from slipviz.recordings.source import open_recording  # lazy: the reader pulls rosbags in

    path, profile, cache_dir, key = job
    try:
        recording = open_recording(path, **({"profile": profile} if profile is not None else {}))
        try:
            trial, problem = extract_trial(recording), None
        finally:
            close = getattr(recording, "close", None)
            if callable(close):
                close()
    except RecordingError as exc:
        trial, problem = None, (exc.problem, exc.fix, str(exc))
    if trial is not None and cache_dir and key:
        FeatureCache(cache_dir).put(key, trial)
    return trial, problem


#: fewer recordings to decode than this per worker and the pool's start-up (imports) costs more than it saves
MIN_RECORDINGS_PER_WORKER = 2


def load_trials(
    paths: Iterable[Path],
    cache_dir: Path | str | None = None,
    profile=None,
    on_progress: Callable[[str], None] | None = None,
    workers: int = 1,
    engine: Engine | None = None,
    on_skip: Callable[[Path], None] | None = None,
) -> list[TrialFeatures]:
    """Full-grid features of each recording, from the cache when it is current.

    Recordings not in the cache are decoded by `engine` (default: local
    processes, `workers` of them, 0: all cores; or a Ray cluster, whose nodes
    must all see `cache_dir`); the result is identical to one worker: the same
    arrays in the given order, the same cache entries (written atomically) and
    the same warnings. A recording that cannot be used is skipped with a
    warning (and `on_skip(path)`); none usable -> DatasetError.
    """
    engine = engine or Engine(workers=workers)
    cache = FeatureCache(cache_dir) if cache_dir else None
    paths = [Path(p) for p in paths]
    results: list[TrialFeatures | None] = [None] * len(paths)
    problems: list[str] = []
    todo: list[tuple[int, Path, str | None]] = []
    for i, path in enumerate(paths):
        key = recording_fingerprint(path, profile) if path.exists() else None
        trial = cache.get(key) if cache and key else None
        if trial is None:
            todo.append((i, path, key))
            continue
        results[i] = trial
        if on_progress:
            on_progress(path.name)

    def finish(j: int, outcome) -> None:
        i, path, _ = todo[j]
        trial, problem = outcome
        if problem is not None:
            if len(paths) > 1:  # one recording: the error below is its one line, not a warning and the same again
                warn(path, f"skipped: {problem[0]}", problem[1])
            problems.append(problem[2])
            if on_skip:
                on_skip(path)
        results[i] = trial
        if on_progress:
            on_progress(path.name)

    run_tasks(_extract_one, [(path, profile, str(cache_dir) if cache_dir else None, key) for _, path, key in todo],
              engine, on_result=finish, min_items_per_worker=MIN_RECORDINGS_PER_WORKER)
    trials = [t for t in results if t is not None]
    if not trials:
        if len(paths) == 1 and problems:  # one recording: its own reason is the one line
            raise DatasetError(problems[0])
        raise DatasetError(f"none of the {len(paths)} recordings is usable; run `slipviz inspect` on them")
    return trials


# ---------------------------------------------------------------- table


#: FeatureTable fields that describe the whole table; every other field holds one value per row
TABLE_WIDE_FIELDS = ("features", "modalities", "ft_mode", "excluded", "drop_sources")


@dataclass
class FeatureTable:
    """One row per 10 Hz sample of the used trials: model inputs, labels and where each row came from."""

    features: dict[str, np.ndarray]  # modality -> float32 (n, ...), images in [0, 1]
    trial_id: np.ndarray  # str (n,)
    object: np.ndarray
    pattern: np.ndarray
    condition: np.ndarray
    stamp_ns: np.ndarray  # int64
    t_s: np.ndarray  # seconds since the trial's first tick
    t_drop_s: np.ndarray  # seconds since the drop (NaN when the trial has none)
    label: np.ndarray  # int8, 1 = slip window
    stale: np.ndarray  # bool (n, len(modalities))
    modalities: tuple[str, ...]
    ft_mode: str = "weight"
    excluded: dict[str, str] = field(default_factory=dict)  # trial -> reason, for reports
    #: trial -> where its drop time came from (recordings.types.DROP_SOURCES: "manual" from the label store,
    #: "authors_csv", a detector of `label auto` or of the reader): a model that learns from labels says which
    drop_sources: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.label)

    def select(self, mask: np.ndarray) -> "FeatureTable":
        mask = np.asarray(mask)
        rows = {
            f.name: getattr(self, f.name)[mask]
            for f in dataclasses.fields(self)
            if f.name not in TABLE_WIDE_FIELDS
        }
        return FeatureTable(
            features={k: v[mask] for k, v in self.features.items()},
            modalities=self.modalities,
            ft_mode=self.ft_mode,
            excluded=self.excluded,
            drop_sources=self.drop_sources,
            **rows,
        )

    def trials(self) -> list[str]:
        return list(dict.fromkeys(self.trial_id.tolist()))

    def for_model(self, detector, source: str = "dataset") -> "FeatureTable":
        """The columns `detector` reads (its ``modalities``, its F/T as ``ft_mode``), or DatasetError naming
        `source` and the build that gives them: a table of the other F/T mode failed deep inside the model
        ("features['ft'] has shape (438, 6), expected (n, 1)")."""
        modalities = tuple(detector.modalities)
        missing = [m for m in modalities if m not in self.features]
        if missing:
            raise DatasetError(f"{source}: the model reads {', '.join(missing)}, which this dataset lacks "
                               f"(it has {', '.join(self.modalities)}); build it with those modalities")
        ft_mode = getattr(detector, "ft_mode", self.ft_mode)
        if "ft" in modalities and ft_mode != self.ft_mode:
            raise DatasetError(f"{source}: the model reads F/T as {ft_mode!r}, this dataset holds it as "
                               f"{self.ft_mode!r}; build it with `slipviz dataset build ... --ft {ft_mode}`")
        return self.with_modalities(modalities)

    def with_modalities(self, modalities: Sequence[str]) -> "FeatureTable":
        missing = [m for m in modalities if m not in self.features]
        if missing:
            raise DatasetError(f"modalities {missing} are not in this dataset (it has {list(self.features)})")
        keep = [self.modalities.index(m) for m in modalities]
        return dataclasses.replace(
            self, features={m: self.features[m] for m in modalities}, modalities=tuple(modalities),
            stale=self.stale[:, keep],
        )

    def save(self, path: Path | str) -> None:
        arrays = {f"feature__{k}": v for k, v in self.features.items()}
        for name in ("trial_id", "object", "pattern", "condition"):
            arrays[name] = getattr(self, name).astype(str)
        for name in ("stamp_ns", "t_s", "t_drop_s", "label", "stale"):
            arrays[name] = getattr(self, name)
        header = {"modalities": list(self.modalities), "ft_mode": self.ft_mode, "excluded": self.excluded,
                  "drop_sources": self.drop_sources, "version": FEATURES_VERSION}
        save_npz(Path(path), arrays, header)

    @classmethod
    def load(cls, path: Path | str) -> "FeatureTable":
        path = Path(path)
        try:
            arrays, header = load_npz(path)
        except FileNotFoundError:
            raise DatasetError(f"{path}: dataset not found; build it with `slipviz dataset build`") from None
        except Exception:
            raise DatasetError(f"{path}: not a slipviz dataset file; rebuild it with `slipviz dataset build`") from None
        features = {k[len("feature__") :]: v for k, v in arrays.items() if k.startswith("feature__")}
        rest = {k: v for k, v in arrays.items() if not k.startswith("feature__")}
        problem = _table_problem(header, features, rest)
        if problem:
            raise DatasetError(f"{path}: not a slipviz dataset file ({problem}); rebuild it with `slipviz dataset build`")
        try:
            return cls(features=features, modalities=tuple(header["modalities"]), ft_mode=header["ft_mode"],
                       excluded=header.get("excluded", {}), drop_sources=header.get("drop_sources", {}), **rest)
        except (KeyError, TypeError):  # an .npz, but not one of ours (a result file, another tool's)
            raise DatasetError(f"{path}: not a slipviz dataset file; rebuild it with `slipviz dataset build`") from None


_ROW_ARRAYS = {"trial_id": "U", "object": "U", "pattern": "U", "condition": "U", "stamp_ns": "i", "t_s": "f",
               "t_drop_s": "f", "label": "i", "stale": "b"}


def _table_problem(header: dict, features: dict[str, np.ndarray], rest: dict[str, np.ndarray]) -> str | None:
    """What makes these arrays no FeatureTable (types, one row count, finite inputs), or None."""
    modalities = header.get("modalities")
    if not isinstance(modalities, list) or not modalities or not all(isinstance(m, str) for m in modalities):
        return "the header's modalities are not a list of names"
    if len(set(modalities)) != len(modalities) or set(modalities) != set(features):
        return "the header's modalities do not match the feature arrays"
    if header.get("ft_mode") not in FT_MODES:
        return f"ft mode {str(header.get('ft_mode'))[:40]!r} is unknown"
    excluded = header.get("excluded", {})
    if not isinstance(excluded, dict) or not all(isinstance(v, str) for v in excluded.values()):
        return "the header's exclusions are not a mapping of trial to reason"
    sources = header.get("drop_sources", {})  # datasets written before it have none
    if not isinstance(sources, dict) or not all(isinstance(v, str) for v in sources.values()):
        return "the header's drop sources are not a mapping of trial to source"
    if set(rest) != set(_ROW_ARRAYS):
        return "row arrays are missing or unknown"
    n = len(rest["label"]) if rest["label"].ndim else -1
    for name, kind in _ROW_ARRAYS.items():
        a = rest[name]
        if a.dtype.kind != kind or a.ndim < 1 or len(a) != n:
            return f"array {name} has dtype {a.dtype} and shape {a.shape}"
    if rest["stale"].shape != (n, len(modalities)):
        return f"stale flags have shape {rest['stale'].shape}, not ({n}, {len(modalities)})"
    for name, a in features.items():
        if a.dtype.kind != "f" or a.ndim < 2 or len(a) != n:
            return f"feature {name[:40]!r} has dtype {a.dtype} and shape {a.shape}"
        if not np.isfinite(a).all():
            return f"feature {name[:40]!r} holds NaN or infinite values"
    if not np.isfinite(rest["t_s"]).all():
        return "row times hold NaN or infinite values"
    return None


def listed(ids: Sequence[str], shown: int = 3) -> str:
    """The first few ids and how many more: one warning line names what it is about without growing long."""
    return ", ".join(ids[:shown]) + (f" and {len(ids) - shown} more" if len(ids) > shown else "")


def report_labels(trials: Sequence[TrialFeatures], labels: Mapping[str, TrialLabel]) -> list[str]:
    """Warn (and return the lines) about labels that cannot do what they say: a trial id no recording has,
    a drop outside its recording. Without this a typo or a wrong drop silently turns a slip into "all normal"."""
    lines: list[str] = []
    ids = {t.meta.trial_id: t for t in trials}
    dangling = sorted(tid for tid, label in labels.items() if tid not in ids and (label.drop_ns is not None or label.drop_s is not None))
    if dangling:
        lines.append(warn("labels", f"{len(dangling)} label(s) match no recording given ({listed(dangling)})",
                          "check the trial ids (`slipviz label list`) or add their recordings"))
    for tid, label in labels.items():
        trial = ids.get(tid)
        if trial is None or label.excluded:
            continue
        drop_ns, _ = effective_drop(trial.meta, label)
        if drop_ns is not None and len(trial.ticks_ns) and not trial.ticks_ns[0] <= drop_ns <= trial.ticks_ns[-1]:
            lines.append(warn(trial.meta.source, f"the label of trial {tid} puts the drop outside the recording "
                              f"({(drop_ns - trial.ticks_ns[0]) / 1e9:.2f} s from its first tick)",
                              "its rows count as normal; fix the label with `slipviz label set`"))
    return lines


def assemble(
    trials: Sequence[TrialFeatures],
    labels: Mapping[str, TrialLabel] | None = None,
    modalities: Sequence[str] = PAPER_MODALITIES,
    ft_mode: str = "weight",
) -> FeatureTable:
    """Rows of the usable trials, cropped at drop + 0.5 s, with slip labels.

    Labels override detected drop times and exclude trials. A trial lacking a
    requested modality is left out with a warning.
    """
    if ft_mode not in FT_MODES:
        raise DatasetError(f"ft mode {ft_mode!r} unknown; use one of {FT_MODES}")
    labels = labels or {}
    modalities = tuple(modalities)
    parts: list[dict] = []
    excluded: dict[str, str] = {}
    sources: dict[str, str] = {}
    report_labels(trials, labels)
    for trial in trials:
        meta = trial.meta
        label = labels.get(meta.trial_id)
        if label is not None and label.excluded:
            excluded[meta.trial_id] = label.reason or "excluded"
            continue
        missing = [m for m in modalities if not modality(m).available(trial.arrays, ft_mode)]
        if missing:
            warn(meta.source, f"trial {meta.trial_id} lacks {missing}", "left out of this dataset; check its topics")
            excluded[meta.trial_id] = f"missing {missing}"
            continue
        drop_ns, source = effective_drop(meta, label)
        if drop_ns is not None:
            sources[meta.trial_id] = source
        ticks = trial.ticks_ns
        rows = ticks <= drop_ns + ABNORMAL_WINDOW_NS if drop_ns is not None else np.ones(len(ticks), bool)
        ticks = ticks[rows]
        n = len(ticks)
        parts.append(
            {
                "features": {m: modality(m).inputs(trial.arrays, rows, ft_mode) for m in modalities},
                "trial_id": np.full(n, meta.trial_id, dtype=object),
                "object": np.full(n, meta.object or "unknown", dtype=object),
                "pattern": np.full(n, meta.pattern or "unknown", dtype=object),
                "condition": np.full(n, meta.condition or "unknown", dtype=object),
                "stamp_ns": ticks,
                "t_s": (ticks - trial.ticks_ns[0]) / 1e9,
                "t_drop_s": (ticks - drop_ns) / 1e9 if drop_ns is not None else np.full(n, np.nan),
                "label": slip_labels(ticks, drop_ns),
                "stale": np.stack(
                    [trial.stale.get(m, np.zeros(len(trial.ticks_ns), bool))[rows] for m in modalities], axis=1
                ),
            }
        )
    if not parts:
        by_label = sum(1 for t in trials if (lab := labels.get(t.meta.trial_id)) is not None and lab.excluded)
        if trials and by_label == len(trials):
            raise DatasetError(f"all {len(trials)} trial(s) are excluded by the labels; include some "
                               "(`slipviz label include TRIAL`) or build without --labels")
        raise DatasetError(f"no trial is left: {by_label} of {len(trials)} excluded by the labels, the others lack a "
                           "modality (the warnings above); check their topics or choose --modalities")
    cat = lambda key: np.concatenate([p[key] for p in parts])  # noqa: E731
    return FeatureTable(
        features={m: np.concatenate([p["features"][m] for p in parts]) for m in modalities},
        trial_id=cat("trial_id").astype(str),
        object=cat("object").astype(str),
        pattern=cat("pattern").astype(str),
        condition=cat("condition").astype(str),
        stamp_ns=cat("stamp_ns").astype(np.int64),
        t_s=cat("t_s"),
        t_drop_s=cat("t_drop_s"),
        label=cat("label").astype(np.int8),
        stale=cat("stale"),
        modalities=modalities,
        ft_mode=ft_mode,
        excluded=excluded,
        drop_sources=sources,
    )


def refuse_duplicate_trials(trials: Sequence[TrialFeatures]) -> None:
    """DatasetError naming the trial ids that more than one recording holds (a folder and its copy).

    Trial ids come from the content, so a copy has the same id: its rows would merge into one trial, twice
    as long, and could land on both sides of a split.
    """
    sources: dict[str, list[str]] = {}
    for trial in trials:
        sources.setdefault(trial.meta.trial_id, []).append(trial.meta.source)
    twice = {tid: where for tid, where in sources.items() if len(where) > 1}
    if twice:
        tid, where = next(iter(twice.items()))
        also = f" ({len(twice)} trials are in more than one: {listed(list(twice))})" if len(twice) > 1 else ""
        raise DatasetError(f"{where[1]}: trial {tid} is also in {where[0]}{also}; give each recording once "
                           "(leave out the copy)")


def build_dataset(
    paths: Sequence[Path | str],
    *,
    cache_dir: Path | str | None = None,
    labels: Mapping[str, TrialLabel] | None = None,
    modalities: Sequence[str] | None = None,
    ft_mode: str = "weight",
    frames_root: Path | str | None = None,
    profile=None,
    on_progress: Callable[[str, int], None] | None = None,
    workers: int = 1,
    condition: str | None = None,
    engine: Engine | None = None,
    on_skip: Callable[[Path], None] | None = None,
) -> FeatureTable:
    """What `slipviz dataset build` does: recordings (or the authors' table CSVs) -> one FeatureTable.

    `modalities` default: every modality all trials share (opt-in ones only
    when named). `on_progress(name, total)` runs after each recording, `on_skip(path)` for each skipped as
    unusable; `engine` (or `workers` local processes) decodes the recordings, see load_trials.
    `condition` names the condition of table rows (their CSV does not say it).
    """
    from slipviz.recordings.source import find_recordings, no_recordings  # lazy: the reader pulls rosbags in

    paths = [Path(p) for p in paths]
    if ft_mode not in FT_MODES:  # before any recording is decoded
        raise DatasetError(f"--ft {ft_mode!r} is not one of {', '.join(FT_MODES)}")
    if paths and not any(p.exists() for p in paths):
        raise DatasetError(f"{paths[0]}: path does not exist; check the path")
    if paths and any(p.suffix.lower() == ".csv" for p in paths):
        if not all(p.suffix.lower() == ".csv" for p in paths):
            raise DatasetError("give either the authors' table CSVs or recordings, not both in one dataset")
        table = tables_from_authors(paths, frames_root, labels=labels, condition=condition)
        return table.with_modalities(modalities) if modalities else table
    if condition is not None:
        raise DatasetError(f"--condition {condition}: recordings carry their own condition; it is for the authors' "
                           "table CSVs, whose rows do not say it")
    found = find_recordings(paths)
    if not found:
        raise no_recordings(paths, DatasetError)
    step = (lambda name: on_progress(name, len(found))) if on_progress else None
    trials = load_trials(found, cache_dir=cache_dir, profile=profile, on_progress=step, workers=workers, engine=engine,
                         on_skip=on_skip)
    refuse_duplicate_trials(trials)
    if modalities is None:
        modalities = default_dataset_modalities(set.intersection(*(set(t.modalities) for t in trials)))
    return assemble(trials, labels, modalities, ft_mode)


# ---------------------------------------------------------------- the authors' synchronised tables


def tables_from_authors(
    paths: Sequence[Path | str],
    frames_root: Path | str | None = None,
    *,
    labels: Mapping[str, TrialLabel] | None = None,
    condition: str | None = None,
) -> FeatureTable:
    """Several of the authors' table CSVs as one FeatureTable, with labels and a condition applied.

    A trial id in two files is refused (one episode counted twice would leak
    between train and test); `condition` fills the column the CSVs lack.
    """
    from slipviz.recordings.types import CONDITIONS

    if condition is not None and condition not in CONDITIONS:
        raise DatasetError(f"--condition {condition!r} is not one of {', '.join(CONDITIONS)}")
    tables = [table_from_authors(p, frames_root) for p in paths]
    refuse_shared_trials(tables, paths, "give each episode once")
    common = [m for m in tables[0].modalities if all(m in t.modalities for t in tables)]
    if not common:
        raise DatasetError(f"the tables {', '.join(map(str, paths))} share no modality")
    table = concat_tables([t.with_modalities(common) for t in tables])
    if condition is not None:
        table = dataclasses.replace(table, condition=np.full(len(table), condition))
    return relabel_table(table, labels) if labels else table


def refuse_shared_trials(tables: Sequence[FeatureTable], names: Sequence[Path | str], fix: str) -> None:
    """DatasetError when a trial id is in two of the tables: one trial counted twice would leak between train
    and test, or count its drops and minutes twice in a judgement."""
    seen: dict[str, Path | str] = {}
    for name, table in zip(names, tables):
        for tid in table.trials():
            if tid in seen:
                raise DatasetError(f"{name}: trial {tid} is also in {seen[tid]}; {fix}")
            seen[tid] = name


def concat_tables(tables: Sequence[FeatureTable]) -> FeatureTable:
    """Rows of tables with the same modalities, one after the other."""
    first = tables[0]
    rows = {f.name: np.concatenate([getattr(t, f.name) for t in tables])
            for f in dataclasses.fields(first) if f.name not in TABLE_WIDE_FIELDS}
    features = {m: np.concatenate([t.features[m] for t in tables]) for m in first.modalities}
    excluded = {k: v for t in tables for k, v in t.excluded.items()}
    sources = {k: v for t in tables for k, v in t.drop_sources.items()}
    return FeatureTable(features=features, modalities=first.modalities, ft_mode=first.ft_mode, excluded=excluded,
                        drop_sources=sources, **rows)


def relabel_table(table: FeatureTable, labels: Mapping[str, TrialLabel]) -> FeatureTable:
    """A label store applied to table rows: excluded trials leave, a drop time set by hand relabels its trial.

    As for recordings: 1 in [drop, drop + 0.5 s], rows after that are not used.
    A label whose trial is in no table is reported, as dataset build does for recordings.
    """
    ids = set(table.trials())
    dangling = sorted(tid for tid in labels if tid not in ids)
    if dangling:
        warn("labels", f"{len(dangling)} label(s) match no trial of the tables ({listed(dangling)})",
             "check the trial ids (`slipviz label list`) against the tables' data_dir column")
    keep = np.ones(len(table), bool)
    label, t_drop = table.label.copy(), table.t_drop_s.copy()
    excluded = dict(table.excluded)
    sources = dict(table.drop_sources)
    for tid, entry in labels.items():
        rows = table.trial_id == tid
        if tid not in ids:
            continue
        if entry.excluded:
            keep &= ~rows
            excluded[tid] = entry.reason or "excluded"
            continue
        stamps = table.stamp_ns[rows]
        if entry.drop_s is not None:
            drop_ns = stamp_at(int(stamps[0]), entry.drop_s)
        elif entry.drop_ns is not None:
            drop_ns = int(entry.drop_ns)  # on the table's own clock (seconds since the episode start)
        else:
            continue
        if not stamps[0] <= drop_ns <= stamps[-1]:
            warn("labels", f"the label of trial {tid} puts the drop outside its rows "
                 f"({(drop_ns - stamps[0]) / 1e9:.2f} s from the first)", "its rows count as normal; fix the label")
        label[rows] = slip_labels(stamps, drop_ns)
        t_drop[rows] = (stamps - drop_ns) / 1e9
        sources[tid] = entry.source or "manual"
        keep[np.flatnonzero(rows)[stamps > drop_ns + ABNORMAL_WINDOW_NS]] = False
    relabelled = dataclasses.replace(table, label=label.astype(np.int8), t_drop_s=t_drop, excluded=excluded,
                                     drop_sources=sources)
    return relabelled.select(keep)


def table_from_authors(path: Path | str, frames_root: Path | str | None = None) -> FeatureTable:
    """The authors' synchronised table CSV as a FeatureTable.

    Its rows are already on a 10 Hz grid with labels, MFCCs (computed the
    authors' way: per-trial max reference, joined by row) and the weight
    scalar. Images come from the trial folders under `frames_root` when given;
    rows whose frames are missing are left out with a warning.
    """
    from slipviz.recordings.authors import parse_trial_name, read_authors_table

    table = read_authors_table(path)
    n = len(table)
    features = table.feature_arrays(frames_root)
    keep = np.ones(n, bool)
    for values in features.values():
        keep &= np.isfinite(values.reshape(n, -1)).all(axis=1)
    if not keep.all():
        warn(path, f"{int((~keep).sum())} of {n} rows lack a frame or a value", "left out; check the trial folders")
    modalities = ordered(features)
    features = {m: features[m] for m in modalities}
    names = [parse_trial_name(d) for d in table.data_dir]
    t_drop = np.full(n, np.nan)
    for trial in table.trials():
        rows = table.rows_of(trial)
        slip = rows[table.label[rows] == 1]
        if len(slip):
            t_drop[rows] = table.t_s[rows] - table.t_s[slip[0]]
    full = FeatureTable(
        features=features,
        trial_id=table.data_dir.astype(str),
        object=np.array([o or "unknown" for o, _, _ in names]),
        pattern=np.array([p or "unknown" for _, p, _ in names]),
        condition=np.array([c or "unknown" for _, _, c in names]),
        stamp_ns=np.round(table.t_s * 1e9).astype(np.int64),
        t_s=table.t_s.astype(float),
        t_drop_s=t_drop,
        label=table.label.astype(np.int8),
        stale=np.zeros((n, len(modalities)), bool),
        modalities=modalities,
        ft_mode="weight",
        drop_sources={t: "authors_csv" for t in table.trials() if (table.label[table.rows_of(t)] == 1).any()},
    )
    if not keep.any():
        raise DatasetError(f"{path}: no usable row; check the table and the trial folders")
    return full.select(keep)
