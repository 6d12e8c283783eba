"""The one error type of the labels layer."""

from __future__ import annotations

from pathlib import Path

from slipviz.errors import SlipvizError, format_problem

RECOVER_FIX = "run `slipviz label recover` to rebuild it from its journal"


class LabelError(SlipvizError):
    """A label store or its journal cannot be used as asked; one line: file, problem, fix."""

    def __init__(self, path: Path | str, problem: str, fix: str):
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        super().__init__(format_problem(path, problem, fix))
