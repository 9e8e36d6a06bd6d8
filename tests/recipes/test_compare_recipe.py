"""The comparison runner: a tiny run of two methods, then its report section in a results page."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "compare_cart_stem_contact.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600,
                          check=False)


def test_run_then_report_writes_the_comparison_section(tmp_path):
    """Two methods for one seed each, 720 env steps, then the report: both rows, the plot, the page kept around it."""
    runs = tmp_path / "runs"
    result = _run("run", "--methods", "graph-qp", "sac", "--seeds", "0", "--jobs", "2", "--root", str(runs),
                  "--frames.graph-qp", "720", "--frames.sac", "720", "--num-cells", "16", "--depth", "1")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "finished graph-qp/0 (exit 0)" in result.stdout and "finished sac/0 (exit 0)" in result.stdout
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    page.write_text("# Results\n\nkept above\n")
    for _ in range(2):  # a second report replaces its section instead of appending another
        report = _run("report", "--runs", str(runs), "--output", str(page))
        assert report.returncode == 0, report.stderr[-3000:]
    text = page.read_text()
    assert text.startswith("# Results\n\nkept above\n") and text.count("<!-- comparison:start -->") == 1
    assert "| SAC | 1 |" in text and "| graph + QP | 1 |" in text
    assert (page.parent / "figures" / "cart_stem_contact_learning_curves.png").is_file()


def test_stacked_sac_seeds_are_reported_as_seeds(tmp_path):
    """Two SAC seeds stacked in one process (--stack 2) come back as two seeds '0.0' and '0.1' of the SAC row."""
    runs = tmp_path / "runs"
    result = _run("run", "--methods", "sac", "--seeds", "0", "1", "--stack", "2", "--root", str(runs),
                  "--frames.sac", "720", "--num-cells", "16", "--depth", "1")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "finished sac/0x2 (exit 0)" in result.stdout and (runs / "sac" / "stack_0x2").is_dir()
    page = tmp_path / "results.md"
    report = _run("report", "--runs", str(runs), "--output", str(page))
    assert report.returncode == 0, report.stderr[-3000:]
    assert "| SAC | 2 |" in page.read_text()
    curves = json.loads((tmp_path / "figures" / "cart_stem_contact_comparison.json").read_text())
    assert [run["seed"] for run in curves["sac"]] == ["0.0", "0.1"]
    assert curves["sac"][0]["steps"] == [720] and curves["sac"][0]["device"] == "cpu"
