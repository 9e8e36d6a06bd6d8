"""Smoke test of the Selector recipe: --help (in this process), and a tiny run in a subprocess that writes every run
output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from recipe_loader import load_recipe, run_recipe_cli

from cgraph_trl.data.selector_data import load_selector, load_selector_checkpoint

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "train_selector.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300,
                          check=False)


def test_help_documents_the_kebab_case_flags(capsys):
    """--help works (exit 0) and lists the documented flags (its command line in this process; the tiny run below
    goes through a real interpreter)."""
    assert run_recipe_cli(SCRIPT.name, "--help") == 0
    out = capsys.readouterr().out
    for flag in ("--num-states", "--num-envs", "--label", "--test-size", "--val-size", "--batch-size", "--lr",
                 "--epochs", "--seed", "--root"):
        assert flag in out, flag


@pytest.mark.slow
def test_tiny_run_writes_config_events_checkpoint_and_summary(tmp_path):
    """2,000 states and 2 epochs: config.json, events, selector.pt and summary.json with disjoint balanced splits."""
    result = _run("--num-states", "2000", "--num-envs", "64", "--epochs", "2", "--test-size", "150", "--val-size",
                  "150", "--torch-threads", "1", "--root", str(tmp_path), "--no-progress")
    assert result.returncode == 0, result.stderr[-3000:]
    (run_dir,) = (tmp_path / "train_selector").iterdir()
    assert list(run_dir.glob("events.out.tfevents.*"))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["num_states"] == 2000 and config["label"] == "config_rule"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert '"test_accuracy"' in result.stdout  # the summary is printed
    assert summary["sizes"]["collected"] == 2000 and summary["sizes"]["distinct"] <= 2000
    assert sum(summary["distinct_class_counts"]["config_rule"]) == summary["sizes"]["distinct"]
    assert summary["sizes"]["test"] == 150 and summary["sizes"]["val"] == 150
    assert sum(summary["test_class_counts"]) == 150 and min(summary["test_class_counts"]) >= 30  # roughly balanced
    smallest = min(summary["distinct_class_counts"]["config_rule"])
    assert sum(summary["sizes"][split] for split in ("train", "val", "test")) == 3 * smallest
    assert sum(map(sum, summary["test_confusion_matrix"])) == 150
    assert summary["exact_duplicate_states_train_test"] == 0
    counts = torch.tensor(summary["label_cross_counts"]["config_rule_vs_contact"])
    assert int(counts.sum()) == summary["sizes"]["distinct"]
    assert summary["label_agreement"]["config_rule_vs_contact"] == float(counts.diag().sum()) / int(counts.sum())
    assert summary["selector_label_agreement_on_test"]["config_rule"] == summary["test_accuracy"]

    checkpoint = load_selector_checkpoint(run_dir / "selector.pt")
    assert checkpoint["metadata"]["test_accuracy"] == summary["test_accuracy"]
    selector = load_selector(run_dir / "selector.pt")
    assert selector.graph.identifier_dim == 64 and selector.encoder.num_cells == [256, 256, 256]
    assert selector.logits(torch.zeros(3, 8)).shape == (3, 3)


def test_first_occurrences_and_balanced_rows():
    """Exact duplicate states keep their first row; the balanced subset has the smallest class's count per class."""
    recipe = load_recipe("train_selector.py")
    observation = torch.tensor([[1.0, 2.0], [3.0, 4.0], [1.0, 2.0], [5.0, 6.0], [3.0, 4.0]])
    assert recipe.first_occurrences(observation).tolist() == [0, 1, 3]
    labels = torch.tensor([0] * 5 + [1] * 20 + [2] * 9)
    rows = recipe.balanced_rows(labels, 3, torch.Generator().manual_seed(0))
    assert len(set(rows.tolist())) == 15 and torch.bincount(labels[rows]).tolist() == [5, 5, 5]
    assert not torch.equal(labels[rows], labels[rows].sort().values)  # classes mixed, not grouped


@pytest.mark.parametrize(("args", "message"), [
    (("--task", "nope"), "unknown task 'nope'"),
    (("--label", "colour"), "task 'cart_stem_contact' has no label entry 'colour'; choose from"),
    (("--test-size", "0"), "test_size and val_size must be positive, got 0 and 50000"),
    (("--val-size", "-5"), "test_size and val_size must be positive, got 50000 and -5"),
    (("--torch-threads", "-1"), "torch_threads must be >= 0 (0: torch's default), got -1"),
    (("--num-states", "0"), "--num-states must be >= 1, got 0"),
    (("--num-envs", "0"), "--num-envs must be >= 1, got 0"),
    (("--batch-size", "0"), "--batch-size must be >= 1, got 0"),
    (("--epochs", "0"), "--epochs must be >= 1, got 0"),
    (("--num-cells", "0"), "--num-cells must be >= 1, got 0"),
    (("--depth", "0"), "--depth must be >= 1, got 0"),
    (("--identifier-dim", "0"), "--identifier-dim must be >= 1, got 0"),
    (("--lr", "0"), "--lr must be > 0, got 0.0"),
    (("--lr", "-1e-3"), "--lr must be > 0, got -0.001"),
    (("--num-states", "1000", "--test-size", "600", "--val-size", "400"),
     "--num-states 1000 cannot hold test 600 + validation 400 + some training states"),
])
def test_bad_configuration_is_one_line_and_writes_no_run(tmp_path, capsys, monkeypatch, args, message):
    """Each bad value or choice stops the recipe before it collects a state: one 'error: ...' line naming the
    flag and the value, exit status 2 (run_cli, as the command line does), no run folder."""
    from cgraph_trl.experiments.config import run_cli

    recipe = load_recipe("train_selector.py")  # in this process: no interpreter start per case
    monkeypatch.setattr(sys, "argv", ["train_selector.py", *args, "--root", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        run_cli(recipe.main, recipe.Config)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "train_selector").exists()


def test_too_few_balanced_states_for_the_splits_is_one_line(tmp_path, capsys, monkeypatch):
    """400 states hold fewer balanced distinct states than test 150 + validation 150 + training need: after the
    collection, one 'error: ...' line that says to collect more, exit status 2."""
    from cgraph_trl.experiments.config import run_cli

    recipe = load_recipe("train_selector.py")
    monkeypatch.setattr(sys, "argv", ["train_selector.py", "--num-states", "400", "--num-envs", "16", "--test-size",
                                      "150", "--val-size", "150", "--no-progress", "--root", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        run_cli(recipe.main, recipe.Config)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "balanced states cannot hold test 150 + validation 150" in err, err
    assert "collect more (--num-states)" in err and err.count("\n") == 1, err
