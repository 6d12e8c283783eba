"""Issue 10's mistakes table as tests: each plausible mistake gets its one line (or warning), no traceback, nothing written.

The cases and the judging live in benchmarks/mistakes.py (`python benchmarks/mistakes.py` prints the table).
Cases that fail today are strict xfails with the reason: when a fix lands the test XPASSes and fails, so the
mark must be removed with it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from mistakes import MISTAKES, check, setup  # noqa: E402

#: what fails today (name -> why); see the report of the mistakes table
KNOWN: dict[str, str] = {}  # cases known to fail: strict xfails, removed as the fixes land (all landed)


def _param(m):
    marks = [pytest.mark.xfail(strict=True, reason=KNOWN[m.name])] if m.name in KNOWN else []
    return pytest.param(m, id=m.name, marks=marks)


def test_known_failures_are_cases():
    assert set(KNOWN) <= {m.name for m in MISTAKES}
    assert len(MISTAKES) >= 47 and len({m.name for m in MISTAKES}) == len(MISTAKES)


@pytest.fixture(scope="module")
def work(tmp_path_factory, one_torch_thread) -> dict[str, str]:
    """12 + 6 short trials, their datasets, a one-epoch model, a saved .rrd, label stores and broken files (~20 s)."""
    return setup(tmp_path_factory.mktemp("mistakes") / "w")


# Order matters only for speed (the feature cache is shared); every case writes to its own names.
# Slow on purpose: the two ablate cases (~10 s and ~1 s), the one-epoch train cases (~2 s each) and the
# subprocess cases without a display (a fresh interpreter each, ~1-7 s).
@pytest.mark.timeout(120)
@pytest.mark.parametrize("mistake", [_param(m) for m in MISTAKES])
def test_mistake(mistake, work):
    outcome = check(mistake, work)
    assert outcome.verdict == "PASS", (
        f"slipviz {' '.join(outcome.argv)}\n{outcome.reason}\nexit {outcome.run.code}\n"
        f"stderr:\n{outcome.run.err}\nstdout (end):\n{outcome.run.out[-800:]}"
    )
