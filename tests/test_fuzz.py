"""A slice of benchmarks/fuzz.py in CI: damaged bags, model files, datasets, profiles, label stores, paths.

Every case runs one slipviz command in a forked child under an address-space
cap; it must exit 0 or 2, print no traceback, keep stderr lines short and
finish in time (see the benchmark's docstring). The full run:

    PYTHONPATH=. python benchmarks/fuzz.py --cases 1000
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the harness forks one child per case")
@pytest.mark.parametrize("seed", [11])
def test_fuzzed_inputs_give_clean_errors(tmp_path, seed):
    report = tmp_path / "fuzz.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "fuzz.py"), "--cases", "50", "--seed", str(seed),
         "--timeout", "30", "--work", str(tmp_path), "--json", str(report)],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert report.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(report.read_text())
    assert result["cases"] == 50
    assert not result["failures"], json.dumps(result["failures"][:5], indent=1)
    assert result["max_growth_mib"] < 1024
    assert proc.returncode == 0
