"""The mistakes table of issue 10: what a new user gets wrong over a day's work, and what slipviz answers.

    python benchmarks/mistakes.py [--markdown OUT.md] [--keep DIR] [-k SUBSTRING]

Sets up a small work folder (12 + 6 short synthetic trials, their datasets, a
one-epoch model, one saved .rrd, a few label stores and broken files), then
runs every mistake below through `slipviz.cli.run` in this process (its stdout
and stderr captured), or in a subprocess where the environment matters (no
display) or a viewer could be started. Each case says what a demanding user
should get:

- ``error``: a non-zero exit, exactly ONE message line on stderr (click's usage
  frame, "Usage: ..." and "Try '... -h' for help.", is not counted; anything
  else is, progress bars too: they mean work was done before the mistake was
  noticed), no traceback, and no file in the work folder created or changed;
- ``warn``: exit 0 and at least one ``warning:`` line;
- ``ok``: exit 0 and no traceback.

``mention`` lists words the message (error) or a warning line (warn) or the
output (ok) must contain, case-insensitively: the file, option or value the
user got wrong. Prints a Markdown table and exits 1 when any case FAILs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ERROR, WARN, OK = "error", "warn", "ok"
NO_DISPLAY = {"DISPLAY": None, "WAYLAND_DISPLAY": None}
#: a no-display refusal must come "at once": interpreter start and imports included, on a loaded 2-core box
AT_ONCE_S = 20.0
#: a subprocess case still running after this is a hang (killed with its process group)
HANG_S = 40.0

#: the short trials of tests/conftest.py TINY_PARAMS, through the CLI
SYNTH = ("--resolution", "64x48", "--duration", "2.5", "--camera-rate", "15", "--head-rate", "10", "-j", "1")


@dataclass(frozen=True)
class Mistake:
    name: str
    args: tuple[str, ...]  # argv after `slipviz`, templated with the work folder's paths ({W}, {ds}, ...)
    expect: str  # ERROR, WARN or OK
    mention: tuple[str, ...] = ()  # words (templated too) the message must contain
    env: dict[str, str | None] | None = None  # run in a subprocess with these changes (None: unset)
    subprocess: bool = False  # run in a subprocess even without env changes
    max_wall_s: float | None = None  # must answer within this many seconds
    writes: bool = True  # warn / ok: may it create or change files? (an error never may)


def M(name: str, args: str, expect: str, *mention: str, **kw) -> Mistake:
    return Mistake(name, tuple(args.split()), expect, tuple(mention), **kw)


# The day's work in order: synth -> inspect -> dataset build -> train -> score -> ablate -> evaluate -> threshold
# -> view -> open -> label -> sidecar -> replay. Paths: see `setup` (every output goes to its own name in {W}).
MISTAKES: list[Mistake] = [
    # -- first contact
    M("--version", "--version", OK, "slipviz 0."),
    M("-h instead of --help", "-h", OK, "Usage"),
    M("-h on a sub-command", "dataset build -h", OK, "--labels"),
    M("command typo `synt`", "synt {W}/s0", ERROR, "synth"),
    # -- synth
    M("synth --trials 0", "synth {W}/s1 --trials 0", ERROR, "--trials"),
    M("synth negative --trials", "synth {W}/s2 --trials -3", ERROR, "--trials"),
    M("synth option typo --trails", "synth {W}/s3 --trails 3", ERROR, "--trials"),
    M("synth --resolution 64by48", "synth {W}/s4 --trials 1 --resolution 64by48", ERROR, "--resolution"),
    M("synth --format ros3", "synth {W}/s5 --trials 1 --format ros3", ERROR, "ros3"),
    M("synth --conditions typo", "synth {W}/s6 --trials 1 --conditions standng", ERROR, "standng"),
    M("synth --objects typo", "synth {W}/s7 --trials 1 --objects bok", ERROR, "bok"),
    M("synth --duration 0", "synth {W}/s8 --trials 1 --duration 0", ERROR, "--duration"),
    M("synth --failed-fraction 1.5", "synth {W}/s9 --trials 1 --failed-fraction 1.5", ERROR, "--failed-fraction"),
    # -- inspect
    M("inspect an empty folder", "inspect {empty}", ERROR, "empty"),
    M("inspect a folder without recordings", "inspect {notes}", ERROR, "notes"),
    M("inspect a missing path", "inspect {W}/missing.bag", ERROR, "missing.bag"),
    M("inspect a text file named .bag", "inspect {fakebag}", ERROR, "fake.bag"),
    M("inspect --profile with bad TOML", "inspect {trial_bag} --profile {badtoml}", ERROR, "bad.toml"),
    M("inspect --profile that does not exist", "inspect {trial_bag} --profile {W}/nope.toml", ERROR, "nope.toml"),
    # -- dataset build
    M("dataset build -o EXISTING_DIR", "dataset build {bags} -o {existing}", ERROR, "existing"),
    M("dataset build -o in a missing folder's parent file", "dataset build {bags} -o {ds}/x.npz", ERROR, "ds.npz"),
    M("dataset build --modalities typo", "dataset build {bags} -o {W}/d1.npz --modalities hand_rgb,forcetorque",
      ERROR, "forcetorque"),
    M("dataset build --ft typo", "dataset build {bags} -o {W}/d2.npz --ft wrnch", ERROR, "wrnch"),
    M("dataset build of an empty folder", "dataset build {empty} -o {W}/d3.npz", ERROR, "empty"),
    M("dataset build of a missing path", "dataset build {W}/missing -o {W}/d4.npz", ERROR, "missing"),
    M("dataset build of a foreign CSV", "dataset build {csv} -o {W}/d5.npz", ERROR, "table.csv"),
    M("dataset build --labels that do not exist", "dataset build {bags} --labels {W}/nolabels.toml -o {W}/d6.npz",
      ERROR, "nolabels.toml"),
    M("dataset build --labels with a dangling label", "dataset build {bags} --labels {dangling} -o {W}/d7.npz",
      WARN, "ghost-trial-000"),
    M("dataset build --labels with a drop outside its recording",
      "dataset build {bags} --labels {outside} -o {W}/d8.npz", WARN, "{trial}"),
    # -- train
    M("train on a CSV", "train {csv} -o {W}/m1.slipviz", ERROR, "table.csv"),
    M("train on a text file named .npz", "train {fakenpz} -o {W}/m2.slipviz", ERROR, "fake.npz"),
    M("train on a missing dataset", "train {W}/missing.npz -o {W}/m3.slipviz", ERROR, "missing.npz"),
    M("train -o under a regular file (the folder cannot exist)", "train {ds} -o {ds}/m.slipviz --epochs 1", ERROR,
      "ds.npz"),
    M("train -o unwritable (/proc)", "train {ds} -o /proc/m.slipviz --epochs 1", ERROR, "/proc"),
    M("train -o EXISTING_DIR", "train {ds} -o {existing} --epochs 1", ERROR, "existing"),
    M("train negative --epochs", "train {ds} -o {W}/m4.slipviz --epochs -1", ERROR, "--epochs"),
    M("train --epochs 0", "train {ds} -o {W}/m5.slipviz --epochs 0", ERROR, "--epochs"),
    M("train --quantile 1.5", "train {ds} -o {W}/m6.slipviz --epochs 1 --quantile 1.5", ERROR, "quantile"),
    M("train --protocol typo", "train {ds} -o {W}/m7.slipviz --epochs 1 --protocol trail", ERROR, "trail"),
    M("train --condition typo", "train {ds} -o {W}/m8.slipviz --epochs 1 --condition standng", ERROR, "standng"),
    M("train --modalities not in the dataset", "train {ds} -o {W}/m9.slipviz --epochs 1 --modalities gripper",
      ERROR, "gripper"),
    M("train option typo --epcohs", "train {ds} -o {W}/m10.slipviz --epcohs 1", ERROR, "--epochs"),
    M("train on 6 trials: tiny test set", "train {other_ds} -o {W}/m11.slipviz --epochs 1", WARN, "test set"),
    M("train -o onto an existing model without --force", "train {ds} -o {model} --epochs 1", ERROR, "--force"),
    M("train -o into a folder that does not exist yet (created)", "train {ds} -o {W}/new/m12.slipviz --epochs 1", OK),
    # -- score
    M("score -o into a directory", "score {model} {ds} -o {existing}", ERROR, "existing"),
    M("score -o with a mistyped extension (.parqet)", "score {model} {ds} -o {W}/scores.parqet", ERROR,
      "scores.parqet"),
    M("score a garbage .slipviz model", "score {garbage} {ds} -o {W}/sc1.csv", ERROR, "garbage.slipviz"),
    M("score with MODEL and DATASET swapped", "score {ds} {model} -o {W}/sc2.csv", ERROR, "ds.npz"),
    M("score a CSV as dataset", "score {model} {csv} -o {W}/sc3.csv", ERROR, "table.csv"),
    # -- ablate / evaluate
    # the slowest case (5 one-epoch models, about 10 s on 2 cores): the "ablate on 12 trials"
    M("ablate on 12 trials (4 per condition): warns, goes on",
      "ablate {ds} -o {W}/abl12 --epochs 1 --protocols trial --conditions standing", WARN, "test set"),
    M("ablate on the 2 standing trials of 6: refused before training, naming the condition",
      "ablate {other_ds} -o {W}/abl6 --epochs 1 --protocols trial --conditions standing", ERROR, "standing"),
    M("ablate --protocols typo", "ablate {ds} -o {W}/abl2 --epochs 1 --protocols trail", ERROR, "trail"),
    M("evaluate an empty folder", "evaluate {empty} -o {W}/rep1", ERROR, "empty"),
    M("evaluate a dataset instead of results", "evaluate {ds} -o {W}/rep2", ERROR, "ds.npz"),
    # -- threshold
    M("threshold --dataset OTHER --apply", "threshold {model} --dataset {other_ds} --quantile 0.95 --apply",
      ERROR, "--force"),
    M("threshold --dataset OTHER (no --apply)", "threshold {model} --dataset {other_ds} --quantile 0.95", WARN),
    M("threshold --quantile 1.5", "threshold {model} --dataset {ds} --quantile 1.5 --apply", ERROR, "quantile 1.5"),
    M("threshold negative --fpr", "threshold {model} --dataset {ds} --fpr -0.1 --apply", ERROR, "-0.1"),
    M("threshold --quantile and --fpr together", "threshold {model} --dataset {ds} --quantile 0.9 --fpr 0.1 --apply",
      ERROR, "--fpr"),
    M("threshold --best-f1-on test", "threshold {model} --dataset {ds} --best-f1-on test --apply", ERROR, "test"),
    M("threshold with MODEL and --dataset swapped", "threshold {ds} --dataset {model} --quantile 0.9 --apply",
      ERROR, "ds.npz"),
    M("threshold a garbage model", "threshold {garbage} --dataset {ds} --quantile 0.9 --apply", ERROR,
      "garbage.slipviz"),
    # -- view / open (no display: a subprocess without DISPLAY / WAYLAND_DISPLAY; open would start a viewer)
    M("view --spawn with no display", "view {trial_bag} --spawn --no-audio", ERROR, "--save",
      env=NO_DISPLAY, max_wall_s=AT_ONCE_S),
    M("view --save and --spawn together", "view {trial_bag} --save {W}/v1.rrd --spawn", ERROR, "--spawn"),
    M("view many trials --save ONE.rrd", "view {bags} --save {W}/v2.rrd --no-audio --no-images", ERROR, "v2.rrd"),
    M("view --connect without rerun+http://", "view {trial_bag} --connect localhost:9876", ERROR, "rerun+http"),
    M("view --connect with no viewer there", "view {trial_bag} --connect {dead_viewer}", ERROR, "{dead_viewer}",
      "connection refused", max_wall_s=AT_ONCE_S),
    M("view -m a garbage model", "view {trial_bag} -m {garbage} --save {W}/v3.rrd", ERROR, "garbage.slipviz"),
    M("view a text file named .bag", "view {fakebag} --save {W}/v4.rrd", ERROR, "fake.bag"),
    M("open a non-rrd file", "open {ds}", ERROR, "ds.npz", env=NO_DISPLAY, max_wall_s=AT_ONCE_S),
    M("open --trial that is not in the file", "open {rrd} --trial no-such-trial", ERROR, "no-such-trial",
      env=NO_DISPLAY, max_wall_s=AT_ONCE_S),
    M("open with no display", "open {rrd}", ERROR, "display", env=NO_DISPLAY, max_wall_s=AT_ONCE_S),
    # -- labels
    M("label set with a mistyped trial id", "label set {trial_typo} --drop-at 1.9 --store {labels}", ERROR,
      "{trial}"),
    M("label set a mistyped id with the --recording",
      "label set {trial_typo} --drop-at 1.9 --recording {trial_bag} --store {W}/new_labels.toml", ERROR, "{trial}"),
    M("label set --drop-at 100 in a 2.5 s trial", "label set {trial} --drop-at 100 --recording {trial_bag} --store {labels}",
      ERROR, "--force"),
    M("label set --drop-at 100 without --recording (the store learnt the end)",
      "label set {trial} --drop-at 100 --store {labels}", ERROR, "--force"),
    M("label set --drop-at and --stamp together",
      "label set {trial} --drop-at 1.9 --stamp 1700000000500000000 --store {labels}", ERROR, "stamp"),
    M("label set --store is a directory", "label set {trial} --drop-at 1.9 --store {existing}", ERROR, "existing"),
    M("label undo on an empty store", "label undo --store {W}/empty_store.toml", ERROR, "undo"),
    M("label list --store with a mistyped path", "label list --store {W}/lables.toml", WARN, "lables.toml",
      writes=False),
    M("label include of an unknown trial", "label include ghost --store {labels}", ERROR, "ghost"),
    M("label command typo `sett`", "label sett {trial} --drop-at 1.9 --store {labels}", ERROR, "set"),
    M("label sidecar --rrd that is not an .rrd", "label sidecar {trial} --rrd {ds} --out {W}/side1.rrd --store {labels}",
      ERROR, "ds.npz"),
    M("label sidecar --out onto the saved --rrd", "label sidecar {trial} --rrd {rrd} --out {rrd} --store {labels}",
      ERROR, "one.rrd"),
    M("label sidecar of a trial not in the --rrd",
      "label sidecar no-such-trial --rrd {rrd} --out {W}/side2.rrd --store {labels}", ERROR, "no-such-trial"),
    # -- replay
    M("replay --spawn with no display", "replay {trial_bag} -m {model} --spawn --no-images", ERROR, "--save",
      env=NO_DISPLAY, max_wall_s=AT_ONCE_S),
    M("replay --connect with no viewer there", "replay {trial_bag} -m {model} --connect {dead_viewer}", ERROR,
      "{dead_viewer}", "connection refused", max_wall_s=AT_ONCE_S),
    M("replay --speed 0", "replay {trial_bag} -m {model} --speed 0 --save {W}/r1.rrd", ERROR, "--speed"),
    M("replay negative --speed", "replay {trial_bag} -m {model} --speed -2 --save {W}/r2.rrd", ERROR, "--speed"),
    M("replay without --model", "replay {trial_bag} --save {W}/r3.rrd", ERROR, "--model"),
    M("replay a garbage model", "replay {trial_bag} -m {garbage} --as-fast-as-possible --save {W}/r4.rrd", ERROR,
      "garbage.slipviz"),
    M("replay a text file named .bag", "replay {fakebag} -m {model} --as-fast-as-possible --save {W}/r5.rrd", ERROR,
      "fake.bag"),
    # -- the right way, for contrast (each must simply work)
    M("inspect a trial (right)", "inspect {trial_bag}", OK, "{trial}"),
    M("score (right)", "score {model} {ds} -o {W}/scores.csv", OK),
    M("label sidecar (right)", "label sidecar {trial} --rrd {rrd} --out {W}/side.rrd --store {labels}", OK),
    M("replay as fast as possible (right)", "replay {trial_bag} -m {model} --as-fast-as-possible --save {W}/r.rrd "
      "--no-images", OK),
]


# --------------------------------------------------------------------------------------------------------------------
# running one command

@dataclass
class Run:
    code: int
    out: str
    err: str
    wall_s: float
    hung: bool = False


def _scrub_env() -> dict[str, str | None]:
    # a store or profile from the user's shell must not leak into the cases
    return {"SLIPVIZ_LABELS": None, "SLIPVIZ_USER": "mistakes"}


@contextlib.contextmanager
def _environ(changes: dict[str, str | None]):
    before = {k: os.environ.get(k) for k in changes}
    try:
        for k, v in changes.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_in_process(argv: list[str], cwd: Path) -> Run:
    """`slipviz ARGV` through slipviz.cli.run, its output captured; an escaping exception is a traceback."""
    import traceback

    from slipviz.cli import run

    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    here = os.getcwd()
    try:
        os.chdir(cwd)
        with _environ(_scrub_env()), warnings.catch_warnings(), \
                contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            warnings.simplefilter("always")  # the same warning in the next case is shown again
            try:
                code = run(argv)
            except BaseException:  # noqa: BLE001 - what a user would see: the interpreter's traceback
                traceback.print_exc(file=err)
                code = 1
    finally:
        os.chdir(here)
    return Run(code, out.getvalue(), err.getvalue(), time.perf_counter() - start)


def run_subprocess(argv: list[str], cwd: Path, env_changes: dict[str, str | None]) -> Run:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for k, v in {**_scrub_env(), **env_changes}.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", *argv], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=HANG_S)
        hung = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # its own session: the viewer it may have started goes too
        out, err = proc.communicate()
        hung = True
    return Run(proc.returncode if not hung else -9, out, err, time.perf_counter() - start, hung)


# --------------------------------------------------------------------------------------------------------------------
# the work folder

def _cli(paths: dict[str, str], cwd: Path, *args: str) -> None:
    result = run_in_process([a.format(**paths) for a in args], cwd)
    if result.code != 0:
        raise RuntimeError(f"setup step `slipviz {' '.join(args)}` failed ({result.code}):\n{result.err}")


def setup(work: Path) -> dict[str, str]:
    """The small work folder every case runs in (about 20 s on 2 cores); returns the template paths."""
    work.mkdir(parents=True, exist_ok=True)
    p = {"W": str(work)}
    p |= {k: str(work / v) for k, v in {
        "bags": "bags", "other": "other", "ds": "ds.npz", "other_ds": "other.npz", "model": "model.slipviz",
        "rrd": "one.rrd", "labels": "labels.toml", "dangling": "dangling.toml", "outside": "outside.toml",
        "empty": "empty", "notes": "notes", "existing": "existing", "fakebag": "fake.bag", "fakenpz": "fake.npz",
        "garbage": "garbage.slipviz", "csv": "table.csv", "badtoml": "bad.toml",
    }.items()}
    _cli(p, work, "synth", "{bags}", "--trials", "12", "--seed", "1", *SYNTH)
    _cli(p, work, "synth", "{other}", "--trials", "6", "--seed", "2", *SYNTH)
    trial = sorted(d.name for d in Path(p["bags"]).iterdir() if d.is_dir())[0]
    p |= {"trial": trial, "trial_bag": str(Path(p["bags"]) / trial), "trial_typo": trial[:-1] + "2"}
    assert not (Path(p["bags"]) / p["trial_typo"]).exists()
    _cli(p, work, "dataset", "build", "{bags}", "-o", "{ds}", "-j", "1")  # cache: {W}/.slipviz/cache
    _cli(p, work, "dataset", "build", "{other}", "-o", "{other_ds}", "-j", "1")
    _cli(p, work, "train", "{ds}", "-o", "{model}", "--epochs", "1")
    _cli(p, work, "view", "{trial_bag}", "-m", "{model}", "--save", "{rrd}", "--no-audio")
    _cli(p, work, "label", "set", "{trial}", "--drop-at", "1.9", "--recording", "{trial_bag}", "--store", "{labels}")
    _cli(p, work, "label", "set", "ghost-trial-000", "--stamp", "1700000000500000000", "--force", "--store",
         "{dangling}")
    _cli(p, work, "label", "set", "{trial}", "--drop-at", "100", "--recording", "{trial_bag}", "--force", "--store",
         "{outside}")
    for name in ("empty", "notes", "existing"):
        Path(p[name]).mkdir()
    (work / "notes" / "README.txt").write_text("field notes, no recordings here\n")
    (work / "existing" / "keep.txt").write_text("an existing folder\n")
    Path(p["fakebag"]).write_text("this is not a rosbag\n")
    Path(p["fakenpz"]).write_text("this is not a dataset\n")
    Path(p["garbage"]).write_bytes(os.urandom(4096))
    Path(p["csv"]).write_text("a,b,c\n1,2,3\n4,5,6\n")
    Path(p["badtoml"]).write_text("[roles\nft = '/wrench\n")
    with socket.socket() as free:  # a port nobody listens on: a viewer URL with no viewer behind it
        free.bind(("127.0.0.1", 0))
        p["dead_viewer"] = f"rerun+http://127.0.0.1:{free.getsockname()[1]}/proxy"
    return p


# --------------------------------------------------------------------------------------------------------------------
# judging

#: click's usage frame around its one "Error: ..." line
_FRAME = re.compile(r"^(Usage: slipviz\b.*|Try 'slipviz.* -h' for help\.)$")


def _snapshot(work: Path) -> dict[str, tuple[int, int]]:
    state = {}
    for dirpath, dirnames, filenames in os.walk(work):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            try:
                st = path.lstat()
            except OSError:
                continue
            state[str(path.relative_to(work))] = (st.st_size, 0 if path.is_dir() else st.st_mtime_ns)
    return state


def _written(before: dict, after: dict) -> list[str]:
    new = [k for k in after if k not in before]
    changed = [k for k in after if k in before and after[k] != before[k] and after[k][1]]
    # a new folder and the files in it: name the top-most only
    tops = sorted(k for k in new + changed if not any(k.startswith(o + os.sep) for o in new if o != k))
    return tops


@dataclass
class Outcome:
    mistake: Mistake
    argv: list[str]
    run: Run
    written: list[str]
    lines: list[str] = field(default_factory=list)  # stderr message lines (non-empty, click frame left out)
    traceback: bool = False
    verdict: str = "PASS"
    reason: str = ""


def judge(m: Mistake, argv: list[str], r: Run, written: list[str], paths: dict[str, str]) -> Outcome:
    lines = [ln for ln in (s.strip() for s in r.err.splitlines()) if ln and not _FRAME.match(ln)]
    o = Outcome(m, argv, r, written, lines, traceback="Traceback (most recent call last)" in r.err + r.out)
    why = []
    mention = [w.format(**paths).lower() for w in m.mention]
    if r.hung:
        why.append(f"hung: still running after {HANG_S:.0f} s (killed)")
    if o.traceback:
        why.append("traceback")
    if m.expect == ERROR:
        if r.code == 0:
            why.append("exit 0")
        if len(lines) != 1:
            why.append(f"{len(lines)} stderr lines, not 1")
        if written:
            why.append("wrote " + ", ".join(written[:3]) + (" ..." if len(written) > 3 else ""))
        text = " ".join(lines).lower()
        missing = [w for w in mention if w not in text]
        if missing and lines:
            why.append("does not name " + ", ".join(repr(w) for w in missing))
    else:
        if r.code != 0:
            why.append(f"exit {r.code}")
        if written and not m.writes:
            why.append("wrote " + ", ".join(written[:3]))
        warned = [ln for ln in lines if ln.lower().startswith("warning:")]
        if m.expect == WARN and not warned and r.code == 0:
            why.append("no warning")
        text = (" ".join(warned) if m.expect == WARN else r.out + r.err).lower()
        missing = [w for w in mention if w not in text]
        if missing and (warned or m.expect == OK) and r.code == 0:
            why.append(("no warning names " if m.expect == WARN else "output lacks ") + ", ".join(map(repr, missing)))
    if m.max_wall_s is not None and r.wall_s > m.max_wall_s and not r.hung:
        why.append(f"took {r.wall_s:.0f} s")
    if why:
        o.verdict, o.reason = "FAIL", "; ".join(why)
    return o


def check(m: Mistake, paths: dict[str, str]) -> Outcome:
    work = Path(paths["W"])
    argv = [a.format(**paths) for a in m.args]
    before = _snapshot(work)
    if m.env is not None or m.subprocess:
        r = run_subprocess(argv, work, m.env or {})
    else:
        r = run_in_process(argv, work)
    return judge(m, argv, r, _written(before, _snapshot(work)), paths)


# --------------------------------------------------------------------------------------------------------------------
# the table

def _cell(text: str, limit: int = 160) -> str:
    text = text.replace("|", "\\|").replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shown_line(o: Outcome) -> str:
    """The line that matters: the error for an error case, else the first warning, else the first line."""
    want = ("error:",) if o.mistake.expect == ERROR else ("warning:",)
    return next((ln for ln in o.lines if ln.lower().startswith(want)), o.lines[0] if o.lines else "")


def table(outcomes: list[Outcome]) -> str:
    rows = ["| # | mistake | expected | exit | stderr lines | traceback? | files written | verdict |",
            "|---|---|---|---|---|---|---|---|"]
    for i, o in enumerate(outcomes, 1):
        first = _shown_line(o)
        shown = f"{len(o.lines)}: `{_cell(first, 140)}`" if o.lines else "0"
        rows.append(f"| {i} | {_cell(o.mistake.name)} | {o.mistake.expect} | {o.run.code} | {shown} | "
                    f"{'yes' if o.traceback else 'no'} | {_cell(', '.join(o.written) or '-', 80)} | "
                    f"{o.verdict}{' (' + _cell(o.reason, 120) + ')' if o.reason else ''} |")
    passed = sum(o.verdict == "PASS" for o in outcomes)
    rows.append("")
    rows.append(f"{passed} of {len(outcomes)} PASS")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--markdown", type=Path, help="also write the table to this file")
    parser.add_argument("--keep", type=Path, help="work folder to use and keep (default: a temporary one)")
    parser.add_argument("-k", dest="only", help="only the mistakes whose name contains this")
    parser.add_argument("-v", action="store_true", help="print each failing case's full output")
    args = parser.parse_args(argv)
    with contextlib.ExitStack() as stack:
        work = args.keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="slipviz-mistakes-")))
        if args.keep and work.exists():
            shutil.rmtree(work)
        import torch

        torch.set_num_threads(1)  # a shared 2-core machine: more threads only spin
        start = time.perf_counter()
        paths = setup(work / "w")
        print(f"setup: {time.perf_counter() - start:.1f} s in {work / 'w'}", file=sys.stderr)
        outcomes = []
        for m in MISTAKES:
            if args.only and args.only not in m.name:
                continue
            o = check(m, paths)
            outcomes.append(o)
            print(f"{o.verdict} {o.run.wall_s:5.1f} s  {m.name}" + (f": {o.reason}" if o.reason else ""), file=sys.stderr)
            if args.v and o.verdict == "FAIL":
                print(f"  $ slipviz {' '.join(o.argv)}\n  exit {o.run.code}\n  stderr: {o.run.err!r}\n"
                      f"  stdout: {o.run.out[-600:]!r}", file=sys.stderr)
        print(f"total: {time.perf_counter() - start:.1f} s", file=sys.stderr)
    text = table(outcomes)
    print(text)
    if args.markdown:
        args.markdown.write_text(text + "\n")
    return 1 if any(o.verdict == "FAIL" for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
