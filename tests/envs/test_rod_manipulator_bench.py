"""The RodManipulator benchmark recipe runs end to end on a tiny budget and writes its JSON (CPU)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # a subprocess that compiles Newton's kernels
def test_benchmark_recipe_writes_rates_and_a_profile_split(tmp_path):
    """Two worlds, one timed step: positive env-steps/s for both paths; the profile split's three timed phases
    (Newton's solver, Newton's collision, our kernels) were each timed (a share > 0: a phase timer that stops
    recording shows as 0) and fit inside the step's wall time (the torch glue, the remainder, > 0), so the shares,
    the remainder included, sum to one."""
    output = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(ROOT / "recipes" / "bench" / "bench_rod_manipulator.py"), "--worlds", "2",
                    "--steps", "1", "--warmup", "1", "--profile-steps", "1", "--output", str(output)], check=True,
                   timeout=600, capture_output=True, text=True)
    result = json.loads(output.read_text())
    row = result["results"][0]
    assert row["num_worlds"] == 2 and row["sim_env_steps_per_s"] > 0 and row["torchrl_env_steps_per_s"] > 0
    profile = row["profile"]
    assert set(profile) == {"solver", "collision", "our_kernels", "torch_glue"}
    assert all(0.0 < share < 1.0 for share in profile.values()), profile
    assert sum(profile.values()) == pytest.approx(1.0, abs=1e-6)
    assert result["machine"]["newton"] == "1.8.0"
