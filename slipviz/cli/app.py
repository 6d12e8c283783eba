"""The Typer application and the one place errors become one-line messages."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperArgument, TyperOption

from slipviz.errors import RecordingWarning, SlipvizError, one_line

app = typer.Typer(
    name="slipviz",
    help="Object-slip detection workbench: recordings, detector, Rerun review, labels.\n\n"
    "A day's work: synth (or your bags) -> inspect -> dataset build -> train -> evaluate -> view -> "
    "label -> threshold -> replay. `slipviz demo` runs the main job on the committed recordings.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
err = Console(stderr=True, highlight=False)
# piped or redirected: wide enough that topic names and tables are not wrapped at 80 columns
out = Console(highlight=False, width=None if sys.stdout.isatty() else 200)


def _version(value: bool) -> None:
    if value:
        from slipviz import __version__

        out.print(f"slipviz {__version__}", markup=False)
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the slipviz version and exit.")
    ] = False,
) -> None:
    """Object-slip detection workbench: recordings, detector, Rerun review, labels.

    A day's work: slipviz synth (or your bags) -> inspect -> dataset build -> train ->
    evaluate -> view -> label -> threshold -> replay. `slipviz demo` runs the main job
    on the committed recordings.
    """
    # a callback keeps `slipviz <command>` a command group even while only one command is registered


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, RecordingWarning):
        # escape: topic names like "[/hsrb/...]" in the text would read as closing markup tags
        err.print(f"[yellow]warning:[/] {escape(one_line(message))}", markup=True, soft_wrap=True)
    else:  # library chatter stays one line too
        err.print(f"warning: {category.__name__}: {one_line(message)}", markup=False, soft_wrap=True)


#: an example per command, shown at the end of its --help (the day's work, on the demo set where it fits)
EXAMPLES: dict[str, tuple[str, ...]] = {
    "demo": ("slipviz demo", "slipviz demo --no-viewer -o out"),
    "inspect": ("slipviz inspect recordings/demo", "slipviz inspect trial.bag --json"),
    "synth": ("slipviz synth bags --trials 24 --seed 1", "slipviz synth recordings/demo --demo"),
    "dataset build": ("slipviz dataset build recordings/demo -o ds.npz", "slipviz dataset build bags --labels labels.toml -o ds.npz -j 4"),
    "train": ("slipviz train ds.npz -o model.slipviz",),
    "score": ("slipviz score model.slipviz ds.npz -o scores.csv",),
    "ablate": ("slipviz ablate ds.npz -o ablation", "slipviz ablate ds.npz -o ablation --fusion both"),
    "evaluate": ("slipviz evaluate ablation -o report",),
    "view": ("slipviz view recordings/demo -m model.slipviz --save review", "slipviz view trial.bag --serve-web"),
    "open": ("slipviz open out/demo.rrd --trial book-forward-standing-000-s1",),
    "threshold": ("slipviz threshold model.slipviz --dataset ds.npz --quantile 0.95",
                  "slipviz threshold model.slipviz --dataset ds.npz --max-false-alarms-per-min 1 --apply"),
    "replay": ("slipviz replay trial.bag --model model.slipviz --as-fast-as-possible --save replay.rrd",),
    "label review": ("slipviz label review recordings/demo --store labels.toml",),
}


def _type_name(annotation) -> str:
    from typing import get_args

    inner = get_args(annotation)[0] if get_args(annotation) else annotation  # list[Path] -> Path
    return {Path: "PATH", int: "N", float: "NUMBER", str: "TEXT"}.get(inner, "VALUE")


def _plain_help(command, path: str = "") -> None:
    """Help in the usual command-line way, for every command at once.

    Typer 0.29 shows Python types (`<list[Path]>`, `<bool>` after a flag, `{paths}...`);
    here options get PATH / N / NUMBER / TEXT, flags nothing, arguments NAME..., and each
    command its examples.
    """
    for param in command.params:
        if isinstance(param, TyperArgument):
            param.__class__ = _PlainArgument
        elif param.metavar is not None:
            continue
        elif isinstance(param, TyperOption) and param.is_flag:
            param.metavar = ""
        elif isinstance(param, TyperOption) and not param.type_descriptor.is_choice:
            param.metavar = _type_name(param.type_descriptor.annotation)
    help_option = command.get_help_option

    def plain_help_option(ctx):
        option = help_option(ctx)
        if option is not None:
            option.metavar = ""
        return option

    command.get_help_option = plain_help_option
    if path in EXAMPLES and not command.epilog:
        command.epilog = "Examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[path])
    for name, sub in getattr(command, "commands", {}).items():
        _plain_help(sub, f"{path} {name}".strip())


def _usage_name(param) -> str:
    name = param.name.upper() + ("..." if param.nargs != 1 else "")
    return name if param.required else f"[{name}]"


class _PlainArgument(TyperArgument):
    """An argument shown as PATHS... in the usage line and the table (not {paths}...)."""

    @property
    def display_name_raw(self) -> str:
        return self.metavar or self.name.upper()

    def _usage_display_name(self) -> str:
        return self.metavar or _usage_name(self)

    def _rich_display_name(self) -> str:
        return self.metavar or _usage_name(self).strip("[]")

    def display_type_rich(self, ctx) -> str:
        return ""  # the name says it


#: the order `slipviz --help` lists commands in (its panels follow): a day's work
WORKFLOW = ("demo", "synth", "inspect", "dataset", "train", "score", "ablate", "evaluate", "threshold",
            "view", "open", "triage", "label", "replay", "serve", "live")


def command():
    """The click command the CLI runs: the Typer app with plain help, commands in workflow order."""
    import typer.main

    root = typer.main.get_command(app)
    _plain_help(root)
    rank = {name: i for i, name in enumerate(WORKFLOW)}
    root.commands = dict(sorted(root.commands.items(), key=lambda item: rank.get(item[0], len(rank))))
    return root


def run(argv: list[str] | None = None) -> int:
    """Run the CLI; SlipvizError becomes one line on stderr and exit code 2."""
    warnings.showwarning = _show_warning
    try:
        code = command().main(args=argv, prog_name="slipviz", standalone_mode=False)
    except SlipvizError as exc:
        err.print(f"error: {one_line(exc)}", markup=False, soft_wrap=True)
        return 2
    except OSError as exc:  # a file the OS refuses (permissions, a full disk, a path too long): one line too
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        err.print(f"error: {one_line(where + (exc.strerror or str(exc)) + '; check the path, its permissions and free space')}",
                  markup=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        code = INTERRUPTED
    except SystemExit as exc:  # typer.Exit inside commands
        return int(exc.code or 0)
    except typer.Abort:
        return 1
    except Exception as exc:  # usage errors (bad option values, unknown commands)
        # typer >= 0.29 raises its vendored click's exceptions; plain click may be absent
        if callable(getattr(exc, "show", None)) and isinstance(getattr(exc, "exit_code", None), int):
            exc.show()
            return exc.exit_code
        raise
    code = code if isinstance(code, int) else 0  # typer.Exit(n) comes back as a return value here
    if code == INTERRUPTED:  # Typer turns Ctrl-C into Exit(130) without a word
        by = "SIGTERM" if _terminated else "Ctrl-C"
        err.print(f"interrupted ({by}): stopped; files are written whole or not at all, so nothing half-written is left",
                  markup=False, soft_wrap=True)
        return TERMINATED if _terminated else code
    return code


#: the exit status of a command stopped by Ctrl-C (128 + SIGINT) or by SIGTERM (128 + 15)
INTERRUPTED = 130
TERMINATED = 143
_terminated = False


def _terminate(signum, frame) -> None:
    """SIGTERM stops a command as Ctrl-C does (a KeyboardInterrupt in the main thread): no write is left
    half-done, and a live recording is closed whole (it was lost, only temp files left)."""
    global _terminated
    from slipviz.errors import Terminated

    _terminated = True
    raise Terminated


def main() -> None:
    import signal

    signal.signal(signal.SIGTERM, _terminate)  # the command line only: a caller of `run` keeps its own handling
    code = run()
    if code in (INTERRUPTED, TERMINATED):
        # Everything the interrupted command was writing has been cleaned up while the KeyboardInterrupt
        # unwound; what is left is the interpreter's own exit, which joins the stopped worker pool's thread,
        # and that thread can wait forever on a result a killed worker half-sent. Ctrl-C must always end.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


ProfileOption = Annotated[
    Optional[Path], typer.Option("--profile", help="TOML topic profile mapping roles to topics (default: HSR).")
]


def topic_profile(path: Path | None):
    """The topic profile a --profile option names (HSR without one)."""
    from slipviz.recordings.profile import HSR, TopicProfile

    return TopicProfile.from_toml(path) if path is not None else HSR


#: view and replay: cameras shrunk for a quick look at large ones (re-encoded as JPEG; 1 passes the bag's bytes through)
ImageScaleOption = Annotated[float, typer.Option(
    "--image-scale", min=0.05, max=1.0,
    help="Shrink every camera frame by this factor (0.05-1), colour re-encoded as JPEG and depth as PNG: a quick "
         "look at large cameras, a smaller .rrd and less viewer memory. 1 (default) keeps the bag's own compressed frames.")]
#: replay and live: a fused model's widest member on a second thread (OnlineDetector parallel_members), opt-in
MemberThreadOption = Annotated[bool, typer.Option(
    "--member-thread/--no-member-thread",
    help="A fused model's widest member (the hybrid's early fusion) scores on a second thread while the others "
         "score: at most ~0.6 ms faster a tick where a core is free and memory is not the limit, slower elsewhere "
         "(docs/online.md). Default: one thread. The scores are the same either way.")]
WorkersOption = Annotated[
    int, typer.Option("--workers", "-j", min=0, help="Worker processes (0: all cores); the results are identical for any number.")
]
EngineOption = Annotated[
    str, typer.Option("--engine", help="Where the work runs: local (processes on this machine) or ray (a Ray cluster; pip install 'slipviz\\[ray]').")
]
AddressOption = Annotated[
    Optional[str], typer.Option("--address", help="With --engine ray: the cluster's head HOST:PORT, or 'auto'; default: a Ray instance on this machine.")
]


def engine_of(workers: int, engine: str = "local", address: str | None = None):
    """The checked Engine of --workers / --engine / --address (one line when Ray is asked for but missing)."""
    from slipviz.engine import Engine

    return Engine(engine, workers, address).check()


class progress_bar:
    """`with progress_bar("Decoding", total) as step: step(name)` — a rich bar on stderr.

    The library's progress callbacks are `(item, total)`: one more done, of `total`
    (known only once the work is listed, so it may come with the first step).
    """

    def __init__(self, description: str, total: int | None = None):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.fields[item]}"), console=err, transient=False,
        )
        self._task = self._progress.add_task(description, total=total, item="")

    def __enter__(self):
        # without a total yet, started at the first step: an error found before any work stays one line
        started = self._progress.tasks[0].total is not None
        if started:
            self._progress.start()

        def step(item="", total: int | None = None) -> None:
            nonlocal started
            if not started:
                self._progress.start()
                started = True
            if total is not None:
                self._progress.update(self._task, total=total)
            self._progress.update(self._task, advance=1, item=str(item))

        return step

    def __exit__(self, exc_type, *exc):
        if exc_type is not None and not self._progress.tasks[0].completed:
            # failed before anything was done: the error is the one line, no empty "0/1" bar above it
            self._progress.update(self._task, visible=False)
        try:
            self._progress.stop()
        except IndexError:  # Ctrl-C landed inside rich's own start(): its live display was never pushed
            pass
        return False
