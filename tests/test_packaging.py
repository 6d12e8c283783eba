"""The set-up the README gives installs the versions the demo and the tests were checked with."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    """A requirement's project name, normalised as pip compares them (PEP 503)."""
    return re.sub(r"[-_.]+", "-", re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)).lower()


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version and "+" not in version, f"constraints.txt: {line!r} is not NAME==VERSION (no local tag)"
            pins[_name(name)] = version
    return pins


def test_every_dependency_is_pinned_by_the_constraints_the_readme_installs_with():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"]) + [r for extra in project["optional-dependencies"].values() for r in extra]
    pins = _pins()
    missing = sorted({_name(r) for r in wanted} - set(pins))
    assert not missing, f"constraints.txt pins no version of {missing}; add them (pip freeze of a checked set-up)"
    assert pins["torch"] == "2.13.0"  # the CPU wheel the README installs first; a local tag would not resolve on PyPI
    readme = (ROOT / "README.md").read_text()
    assert 'pip install -c constraints.txt -e ".[test]" && slipviz demo' in readme
    assert "-c constraints.txt" in (ROOT / ".ci" / "run").read_text()
