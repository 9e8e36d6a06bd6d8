"""The sweep recipe (recipes/sweep.py): its grid, the early-stop rule, and a hopeless tiny trial stopped and
reported (local backend)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_loader import load_recipe
from torch.utils.tensorboard import SummaryWriter

from cgraph_trl.experiments import runner

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "recipes" / "sweep.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600,
                          check=False)


def test_the_grid_is_update_ratio_by_width_by_seed(tmp_path, capsys, monkeypatch):
    """2 update ratios x 2 widths x 2 seeds: 8 trials, one folder each, the flags and the stop rule at half the cap;
    sb3 is refused (no update ratio flag) by sweep.py's command line, in this process: one line, exit 2."""
    sweep = load_recipe("sweep.py", "sweep_recipe")
    root, specs, cap = sweep.make_specs(sweep.Run(method="sac", updates_per_frame=[0.25, 1.0], num_cells=[16, 32],
                                                  seeds=[0, 1], frames=4000, root=str(tmp_path)))
    assert cap == 4000 and len(specs) == 8 and len({spec.folder for spec in specs}) == 8
    assert specs[0].name == "upf_0.25-cells_16/seed_0" and specs[-1].name == "upf_1-cells_32/seed_1"
    assert "--optim.updates-per-frame" in specs[0].args and "--network.num-cells" in specs[0].args
    assert specs[0].stop == runner.StopRule(at_frames=2000, below=0.2, window=8, poll_s=10.0)
    monkeypatch.setattr(sys, "argv", ["sweep.py", "run", "--method", "sb3", "--root", str(tmp_path), "--dry-run"])
    with pytest.raises(SystemExit) as refused:
        sweep.main()
    err = capsys.readouterr().err
    assert refused.value.code == 2 and err.startswith("error: ") and "updates-per-frame" in err and err.count("\n") == 1


def test_the_stop_rule_reads_the_mean_success_at_its_step(tmp_path):
    """At the first evaluation at or past at_frames, the mean of the last `window` success rates against the bar;
    None before that step."""
    writer = SummaryWriter(str(tmp_path))
    for step, success in ((600, 0.0), (1200, 0.1), (1800, 0.5), (2400, 0.9)):
        writer.add_scalar("eval/success_rate", success, step)
    writer.close()
    assert runner._stop_decision(tmp_path, runner.StopRule(at_frames=3000, below=0.5)) is None
    stop, why = runner._stop_decision(tmp_path, runner.StopRule(at_frames=1500, below=0.35, window=2))
    assert stop and "mean success 0.300" in why and "step 1,800" in why  # (0.1 + 0.5) / 2
    stop, _ = runner._stop_decision(tmp_path, runner.StopRule(at_frames=1500, below=0.19, window=8))
    assert not stop  # (0.0 + 0.1 + 0.5) / 3 = 0.2: every evaluation so far when fewer than the window


@pytest.mark.slow
def test_a_hopeless_trial_is_stopped_and_reported(tmp_path):
    """One tiny trial with a bar it cannot pass: stopped at its first evaluation past half its cap, marked in
    attempts.json and in the report's table, which is written into the page between its markers."""
    root = tmp_path / "sweep"
    result = _run("run", "--backend", "local", "--method", "sac", "--updates-per-frame", "0.25", "--num-cells", "16",
                  "--depth", "1", "--seeds", "0", "--frames", "4800", "--stop-below", "1.01", "--stop-poll-s", "1",
                  "--eval-episodes", "10", "--root", str(root))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "stopped-early upf_0.25-cells_16/seed_0" in result.stdout
    attempt = runner.read_attempts(root / "upf_0.25-cells_16" / "seed_0")["attempts"][-1]
    assert attempt["status"] == "stopped-early" and "< 1.01" in attempt["stop_rule"]
    page = tmp_path / "sweeps.md"
    page.write_text("# Sweeps\n\nkept\n")
    report = _run("report", "--root", str(root), "--output", str(page), "--machine", "test")
    assert report.returncode == 0, report.stderr[-3000:]
    text = page.read_text()
    assert text.startswith("# Sweeps\n\nkept\n") and "<!-- sweep:cart_stem_contact:sac:start -->" in text
    row = next(line for line in text.splitlines() if line.startswith("| 0.25 | 16 |"))
    assert row.split("|")[8].strip() == "1"  # stopped early
    assert json.loads((root / "sweep.json").read_text())["cap"] == 4800
