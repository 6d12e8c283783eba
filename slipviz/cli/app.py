"""The Typer application and the one place errors become one-line messages."""

from __future__ import annotations

import sys
import warnings

import typer
from rich.console import Console
from rich.markup import escape

from slipviz.errors import RecordingWarning, SlipvizError, one_line

app = typer.Typer(
    name="slipviz",
    help="Object-slip detection workbench: recordings, detector, Rerun review, labels.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
err = Console(stderr=True, highlight=False)
out = Console(highlight=False)


@app.callback()
def _root() -> None:
    """Object-slip detection workbench: recordings, detector, Rerun review, labels."""
    # a callback keeps `slipviz <command>` a command group even while only one command is registered


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, RecordingWarning):
        # escape: topic names like "[/hsrb/...]" in the text would read as closing markup tags
        err.print(f"[yellow]warning:[/] {escape(one_line(message))}", markup=True, soft_wrap=True)
    else:  # library chatter stays one line too
        err.print(f"warning: {category.__name__}: {one_line(message)}", markup=False, soft_wrap=True)


def run(argv: list[str] | None = None) -> int:
    """Run the CLI; SlipvizError becomes one line on stderr and exit code 2."""
    warnings.showwarning = _show_warning
    try:
        code = app(args=argv, standalone_mode=False)
    except SlipvizError as exc:
        err.print(f"error: {one_line(exc)}", markup=False, soft_wrap=True)
        return 2
    except OSError as exc:  # a file the OS refuses (permissions, a full disk, a path too long): one line too
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        err.print(f"error: {one_line(where + (exc.strerror or str(exc)) + '; check the path, its permissions and free space')}",
                  markup=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        err.print("interrupted", markup=False)
        return 130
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
    return code if isinstance(code, int) else 0  # typer.Exit(n) comes back as a return value here


def main() -> None:
    sys.exit(run())


class progress_bar:
    """`with progress_bar("Decoding", total) as step: step(name)` — a rich bar on stderr."""

    def __init__(self, description: str, total: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.fields[item]}"), console=err, transient=False,
        )
        self._task = self._progress.add_task(description, total=total, item="")

    def __enter__(self):
        self._progress.start()
        return lambda item="": self._progress.update(self._task, advance=1, item=str(item))

    def __exit__(self, *exc):
        self._progress.stop()
        return False
