"""--help reads like a command-line tool's: plain value names, workflow order, an example that works."""

from __future__ import annotations

import re
import shlex

import pytest

from slipviz.cli import run
from slipviz.cli.app import EXAMPLES, WORKFLOW, command


def _commands(group, path=()):
    for name, sub in group.commands.items():
        yield (*path, name), sub
        if hasattr(sub, "commands"):
            yield from _commands(sub, (*path, name))


ALL = [" ".join(path) for path, _ in _commands(command())]


@pytest.mark.parametrize("name", ALL)
def test_help_shows_no_python_types(name, capsys):
    assert run([*name.split(), "--help"]) == 0
    text = capsys.readouterr().out
    assert not re.search(r"<(bool|list\[|path|int|float|str)", text, re.I), text
    assert "{" not in text.split("\n\n")[0] + "".join(l for l in text.splitlines() if "Usage:" in l)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_every_example_names_real_options(name, capsys):
    group = command()
    for line in EXAMPLES[name]:
        words = shlex.split(line)[1:]
        cmd, depth = group, 0
        while hasattr(cmd, "commands") and words[depth] in cmd.commands:
            cmd, depth = cmd.commands[words[depth]], depth + 1
        assert depth == len(name.split()), line
        cmd.make_context(name, words[depth:])  # parses: every option exists and takes what it is given
    assert run([*name.split(), "-h"]) == 0
    assert "Examples:" in capsys.readouterr().out


def test_commands_are_listed_in_workflow_order(capsys):
    assert run(["--help"]) == 0
    text = capsys.readouterr().out
    shown = [m.group(1) for m in re.finditer(r"^│ (\w+) ", text, re.M) if m.group(1) in WORKFLOW]
    assert shown == [c for c in WORKFLOW if c in shown] and len(shown) == len(WORKFLOW)


@pytest.mark.parametrize("name", ALL)
def test_brackets_in_help_are_shown_not_eaten_as_markup(name, capsys):
    """Rich reads "[ray]" as a markup tag and drops it: "pip install 'slipviz[ray]'" printed as "'slipviz'"."""
    cmd = command()
    for word in name.split():
        cmd = cmd.commands[word]
    wanted = {m for p in cmd.params for m in re.findall(r"\w+\\?\[\w+\]", getattr(p, "help", None) or "")}
    assert run([*name.split(), "--help"]) == 0
    shown = re.sub(r"\s*│\s*", " ", capsys.readouterr().out)
    for token in wanted:
        assert token.replace("\\", "") in shown, (token, name)
