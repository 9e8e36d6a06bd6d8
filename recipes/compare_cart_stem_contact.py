"""Compare the methods on CartStemContact over seeds: run them in parallel, then write the comparison page.

Methods (each a recipe of this folder, same simulator, same evaluation: 100 fixed episodes every 600 env steps):
``sac`` (the SAC baseline, same settings as the internal agents), ``sac-sb3`` (the reference's SB3 settings: batch 200,
5 gradient steps per env step), ``graph`` (the configuration-graph agent with SAC internal agents) and ``graph-qp``
(the graph agent with ProxSuite QP internal agents). Every run is one single-threaded process; ``--jobs`` run at once.

Run:
    python recipes/compare_cart_stem_contact.py run --methods sac graph graph-qp --seeds 0 1 2 3 4 --jobs 2
    python recipes/compare_cart_stem_contact.py report --runs runs/compare_cart_stem_contact
The report reads every run's TensorBoard events (complete or cut by ``--time-limit``) and writes learning curves
(mean and spread over seeds of the rolling mean of 8 evaluations) as PNG and a markdown table: steps to solve per
method (first step with rolling success >= 0.9) with the ratio to SAC, final success, wall-clock per run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from cgraph_trl.logging import rolling_mean
from cgraph_trl.trainer import steps_to_solve

RECIPES = Path(__file__).resolve().parent
METHODS = {
    "sac": ["train_sac_cart_stem_contact.py", "--preset", "same-settings"],
    "sac-sb3": ["train_sac_cart_stem_contact.py", "--preset", "sb3"],
    "graph": ["train_graph_cart_stem_contact.py", "--internal", "sac"],
    "graph-qp": ["train_graph_cart_stem_contact.py", "--internal", "qp"],
}
LABELS = {"sac": "SAC", "sac-sb3": "SAC (SB3 settings)", "graph": "graph (SAC internal)", "graph-qp": "graph + QP"}
WINDOW, THRESHOLD = 8, 0.9
MARKERS = ("<!-- comparison:start -->", "<!-- comparison:end -->")


@dataclasses.dataclass
class Run:
    """Launch the runs."""

    methods: list[Literal["sac", "sac-sb3", "graph", "graph-qp"]] = dataclasses.field(
        default_factory=lambda: ["sac", "graph", "graph-qp"])
    """methods to run"""
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4])
    """seeds of every method"""
    jobs: int = 2
    """runs at once (each single-threaded)"""
    root: str = "runs/compare_cart_stem_contact"
    """folder of the runs: <root>/<method>/seed_<k>/<recipe>/<timestamp>/"""
    frames: dict[str, int] = dataclasses.field(
        default_factory=lambda: {"sac": 150_000, "sac-sb3": 150_000, "graph": 100_000, "graph-qp": 60_000})
    """cap of training env steps per method (a run also stops 8 evaluations after it is solved)"""
    num_cells: int = 128
    """hidden width of every network (the paper: 512)"""
    depth: int = 2
    """hidden layers of every network (the paper: 3)"""
    time_limit: float | None = None
    """seconds after which unfinished runs are stopped (their events so far are kept)"""


@dataclasses.dataclass
class Report:
    """Write the comparison page."""

    runs: str = "runs/compare_cart_stem_contact"
    """folder written by the run command"""
    output: str = "docs/results.md"
    """markdown page to write: the part between the comparison markers is replaced, the rest kept (the PNG goes
    under docs/figures/)"""
    machine: str = ""
    """where the runs ran (written into the page)"""


def launch(config: Run) -> None:
    """Runs every (method, seed) as a subprocess, ``jobs`` at a time."""
    queue = [(method, seed) for seed in config.seeds for method in config.methods]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    running: list[tuple[subprocess.Popen, str]] = []
    start = time.monotonic()
    while queue or running:
        while queue and len(running) < config.jobs:
            method, seed = queue.pop(0)
            root = Path(config.root) / method / f"seed_{seed}"
            root.mkdir(parents=True, exist_ok=True)
            script, *flags = METHODS[method]
            command = [sys.executable, str(RECIPES / script), *flags, "--seed", str(seed),
                       "--collector.total-frames", str(config.frames[method]), "--network.num-cells",
                       str(config.num_cells), "--network.depth", str(config.depth), "--logger.root", str(root),
                       "--logger.no-progress"]
            with open(root / "log.txt", "w") as log:  # the child keeps its own handle
                process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
            running.append((process, f"{method}/{seed}"))
            print(f"started {method} seed {seed}", flush=True)
        time.sleep(2.0)
        over = config.time_limit is not None and time.monotonic() - start > config.time_limit
        for process, name in list(running):
            if over and process.poll() is None:
                process.terminate()
            if process.poll() is not None:
                running.remove((process, name))
                print(f"finished {name} (exit {process.returncode}) at {time.monotonic() - start:.0f} s", flush=True)
        if over:
            queue.clear()


def read_run(folder: Path) -> dict | None:
    """Evaluation curve and wall clock of one run folder, from its TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = sorted(folder.glob("**/events.out.tfevents.*"))
    if not events:
        return None
    accumulator = EventAccumulator(str(events[-1].parent), size_guidance={"scalars": 0})
    accumulator.Reload()
    scalars = accumulator.Tags()["scalars"]
    if "eval/success_rate" not in scalars:
        return None
    success = accumulator.Scalars("eval/success_rate")
    returns = accumulator.Scalars("eval/mean_return")
    summary_files = sorted(folder.glob("**/summary.json"))
    return {
        "steps": [event.step for event in success],
        "success": [event.value for event in success],
        "returns": [event.value for event in returns],
        "wall": success[-1].wall_time - success[0].wall_time,
        "complete": bool(summary_files),
    }


def write_report(config: Report) -> None:
    """Aggregates the runs into learning curves (PNG) and a markdown table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root, output = Path(config.runs), Path(config.output)
    results: dict[str, list[dict]] = {}
    for method in METHODS:
        for seed_dir in sorted((root / method).glob("seed_*")):
            run = read_run(seed_dir)
            if run is not None:
                results.setdefault(method, []).append(run | {"seed": int(seed_dir.name.split("_")[1])})
    figures = output.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    rows = []
    sac_median, sac_cap = None, None
    for method, runs in results.items():
        # Runs share the evaluation grid; one that stopped early (solved, then 8 more evaluations) keeps its last
        # evaluation to the end of the longest run of its method.
        longest = max(runs, key=lambda run: len(run["steps"]))
        steps, length = np.array(longest["steps"]), len(longest["steps"])
        for axis, key in ((axes[0], "success"), (axes[1], "returns")):
            padded = [run[key] + [run[key][-1]] * (length - len(run[key])) for run in runs]
            curves = np.array([rolling_mean(values, WINDOW) for values in padded], dtype=float)
            with warnings.catch_warnings():  # windows before the first full one are all NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, spread = np.nanmean(curves, 0), np.nanstd(curves, 0)
            axis.plot(steps, mean, label=f"{LABELS[method]} ({len(runs)} seeds)")
            axis.fill_between(steps, mean - spread, mean + spread, alpha=0.2)
        solved = [steps_to_solve(run["steps"], run["success"], window=WINDOW, threshold=THRESHOLD) for run in runs]
        # an unsolved seed counts as "later than every solved one": the median is finite while most seeds solved
        median = float(np.median([np.inf if step is None else step for step in solved]))
        cap = max(run["steps"][-1] for run in runs)
        if method == "sac":
            sac_median, sac_cap = median, cap
        rows.append((method, runs, solved, median))
    axes[0].axhline(THRESHOLD, color="grey", lw=0.8, ls="--")
    axes[0].set_ylabel(f"success rate (rolling {WINDOW})")
    axes[1].set_ylabel(f"return (rolling {WINDOW})")
    axes[1].set_xlabel("training env steps")
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(figures / "cart_stem_contact_learning_curves.png", dpi=120)
    plt.close(figure)

    lines = [
        MARKERS[0],
        "## CartStemContact: method comparison",
        "",
        f"Machine: {config.machine or platform.platform()}. Written by `python recipes/compare_cart_stem_contact.py "
        f"report --runs {config.runs}` on {time.strftime('%Y-%m-%d')}.",
        "",
        "![learning curves](figures/cart_stem_contact_learning_curves.png)",
        "",
        "| method | seeds | steps to solve per seed | median | ratio to SAC | final success (mean) | evaluated up to "
        "| wall-clock per run (mean) |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for method, runs, solved, median in rows:
        per_seed = ", ".join("–" if s is None else f"{s:,}" for s in solved)
        if sac_median is None or not np.isfinite(median):
            ratio = "–"
        elif np.isfinite(sac_median):
            ratio = f"{median / sac_median:.2f}"
        else:  # SAC's median seed never solved: its steps to solve exceed the steps it was evaluated for
            ratio = f"< {median / sac_cap:.2f}"
        final = np.mean([run["success"][-1] for run in runs])
        last = max(run["steps"][-1] for run in runs)
        wall = np.mean([run["wall"] for run in runs])
        shown = f"{median:,.0f}" if np.isfinite(median) else "–"
        lines.append(f"| {LABELS[method]} | {len(runs)} | {per_seed} | {shown} | {ratio} | {final:.2f} | {last:,} "
                     f"| {wall / 60:.1f} min |")
    lines += ["", "'–': not solved (rolling success < 0.9) within the steps evaluated; the median counts an unsolved "
              "seed as later than every solved one. '< r': SAC's median seed did not solve within the steps it was "
              "evaluated for, so the ratio is below r.", MARKERS[1]]
    section = "\n".join(lines)
    page = output.read_text() if output.exists() else ""
    if MARKERS[0] in page and MARKERS[1] in page:
        head, rest = page.split(MARKERS[0], 1)
        page = head + section + rest.split(MARKERS[1], 1)[1]
    else:
        page = (page.rstrip() + "\n\n" if page else "# Results\n\n") + section + "\n"
    output.write_text(page)
    (figures / "cart_stem_contact_comparison.json").write_text(json.dumps(
        {method: [{k: run[k] for k in ("seed", "steps", "success", "returns", "wall", "complete")} for run in runs]
         for method, runs in results.items()}))
    print("\n".join(lines))


if __name__ == "__main__":
    command = tyro.extras.subcommand_cli_from_dict({"run": Run, "report": Report})
    launch(command) if isinstance(command, Run) else write_report(command)
