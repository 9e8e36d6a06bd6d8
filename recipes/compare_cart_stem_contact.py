"""Compare the methods on CartStemContact over seeds: run them in parallel, then write the comparison page.

Methods (each a recipe of this folder, same simulator, same evaluation: 100 fixed episodes every 600 env steps):
``sac`` (the SAC baseline, same settings as the internal agents), ``sac-sb3`` (the reference's SB3 settings: batch 200,
5 gradient steps per env step), ``graph`` (the configuration-graph agent with SAC internal agents) and ``graph-qp``
(the graph agent with ProxSuite QP internal agents). Every run is one single-threaded process; ``--jobs`` run at once.
With ``--stack G`` the SAC methods train G seeds per process (``--stack`` of their recipe: stacked networks, one
update for all G); the report counts each of them as a seed, named ``<first seed>.<g>``.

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
BASELINES = ("sac", "sac-sb3")
"""The methods a ratio is taken to (the paper's SAC anchor, 140k, is the SB3-settings run)."""
LABELS = {"sac": "SAC", "sac-sb3": "SAC (SB3 settings)", "graph": "graph (SAC internal)", "graph-qp": "graph + QP"}
WINDOW, THRESHOLD = 8, 0.9
LOWER_BAR = 0.5
"""A second, lower success bar: where a method never solves within its cap, the steps to reach this one still give a
measured ratio (not the paper's criterion, reported as such)."""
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
    stack: int = 1
    """seeds of the SAC methods trained together in one process (the graph methods run one seed per process)"""
    device: str = "cpu"
    """device of every run's simulators and networks (e.g. cuda:0; CUDA runs replay their updates as CUDA graphs)"""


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
    if config.stack < 1:
        raise ValueError(f"--stack must be >= 1, got {config.stack}")
    queue = []
    for method in config.methods:
        size = config.stack if method.startswith("sac") else 1
        queue += [(method, config.seeds[i:i + size]) for i in range(0, len(config.seeds), size)]
    queue.sort(key=lambda item: item[1][0])  # seed-major, as before: every method's seed 0 first
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    running: list[tuple[subprocess.Popen, str]] = []
    start = time.monotonic()
    while queue or running:
        while queue and len(running) < config.jobs:
            method, seeds = queue.pop(0)
            tag = str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}x{len(seeds)}"
            root = Path(config.root) / method / f"{'seed' if len(seeds) == 1 else 'stack'}_{tag}"
            root.mkdir(parents=True, exist_ok=True)
            script, *flags = METHODS[method]
            stacking = ["--stack", str(len(seeds))] if len(seeds) > 1 else []
            command = [sys.executable, str(RECIPES / script), *flags, "--seed", str(seeds[0]), *stacking,
                       "--collector.total-frames", str(config.frames[method]), "--network.num-cells",
                       str(config.num_cells), "--network.depth", str(config.depth), "--env.device", config.device,
                       "--logger.root", str(root), "--logger.no-progress"]
            with open(root / "log.txt", "w") as log:  # the child keeps its own handle
                process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
            running.append((process, f"{method}/{tag}"))
            print(f"started {method}/{tag}", flush=True)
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


def read_runs(folder: Path) -> list[dict]:
    """Evaluation curves and wall clock of the run(s) of one folder, from its TensorBoard events: one run, or each
    group ``eval/group_<g>/`` of a stacked run (with ``"group"`` set)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = sorted(folder.glob("**/events.out.tfevents.*"))
    if not events:
        return []
    accumulator = EventAccumulator(str(events[-1].parent), size_guidance={"scalars": 0})
    accumulator.Reload()
    scalars = accumulator.Tags()["scalars"]
    groups = sorted(int(tag.split("/")[1].split("_")[1]) for tag in scalars
                    if tag.startswith("eval/group_") and tag.endswith("/success_rate"))
    prefixes = [(f"eval/group_{g}", g) for g in groups] if groups else [("eval", None)]
    config_files = sorted(folder.glob("**/config.json"))
    device = json.loads(config_files[-1].read_text())["env"]["device"] if config_files else "?"
    complete = bool(sorted(folder.glob("**/summary.json")))
    runs = []
    for prefix, group in prefixes:
        if f"{prefix}/success_rate" not in scalars:
            continue
        success = accumulator.Scalars(f"{prefix}/success_rate")
        returns = accumulator.Scalars(f"{prefix}/mean_return")
        runs.append({"steps": [event.step for event in success], "success": [event.value for event in success],
                     "returns": [event.value for event in returns],
                     "wall": success[-1].wall_time - success[0].wall_time, "complete": complete, "group": group,
                     "device": device})
    return runs


SWAPS = {"qp_node_1": "QP in node 1 (free)", "qp_nodes_0_2": "QP in nodes 0 and 2 (contact)",
         "qp_all_nodes": "QP in every node"}


def transfer_lines(root: Path) -> list[str]:
    """The transfer experiment of every finished graph (SAC internal) run, from its summary.json: the change of mean
    return when its internal agents are swapped for QP agents, per seed and on average."""
    results, episodes = {}, set()
    for summary_file in sorted((root / "graph").glob("seed_*/**/summary.json")):
        summary = json.loads(summary_file.read_text())
        if "transfer" in summary:
            results[summary["seed"]] = summary["transfer"] | {"frames": summary["frames"],
                                                               "success": summary["final_success_rate"]}
            # a config written before the field existed resumed with the recipe's default, 1,000
            episodes.add(json.loads((summary_file.parent / "config.json").read_text()).get("transfer_episodes", 1000))
    if not results:
        return []
    seeds = sorted(results)
    count = " or ".join(f"{n:,}" for n in sorted(episodes))
    lines = ["", f"Transfer (graph with SAC internal agents, each seed's final agent, {count} fixed episodes): "
             "change of the mean return when the internal agents of the listed nodes are replaced by QP agents "
             "(Selector, Evaluators, external agents unchanged).", "",
             "| swap | " + " | ".join(f"seed {seed}" for seed in seeds) + " | mean | mean of \\|change\\| |",
             "|---|" + "---:|" * (len(seeds) + 2),
             "| (trained env steps; own success rate) | " + " | ".join(
                 f"{results[seed]['frames']:,}; {results[seed]['success']:.2f}" for seed in seeds) + " | | |"]
    for key, label in SWAPS.items():
        changes = [results[seed][key]["return_change_percent"] for seed in seeds]
        lines.append(f"| {label} | " + " | ".join(f"{c:+.2f} %" for c in changes)
                     + f" | {np.mean(changes):+.2f} % | {np.mean(np.abs(changes)):.2f} % |")
    return lines


def steps_to_reach(runs: list[dict], threshold: float) -> tuple[list[int | None], float]:
    """Per-seed steps to a rolling success of ``threshold`` and their median, an unsolved seed counting as later
    than every solved one (so the median is finite while most seeds reach it)."""
    reached = [steps_to_solve(run["steps"], run["success"], window=WINDOW, threshold=threshold) for run in runs]
    return reached, float(np.median([np.inf if step is None else step for step in reached]))


def ratio_text(median: float, baseline: tuple[float, int]) -> str:
    """median / the baseline's median; a bound "< r" when the baseline's median seed never got there within the
    steps it was evaluated for; "–" when this method's median did not."""
    base_median, base_cap = baseline
    if not np.isfinite(median):
        return "–"
    if np.isfinite(base_median):
        return f"{median / base_median:.2f}"
    return f"< {median / base_cap:.2f}"


def write_report(config: Report) -> None:
    """Aggregates the runs into learning curves (PNG) and a markdown table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root, output = Path(config.runs), Path(config.output)
    results: dict[str, list[dict]] = {}
    for method in METHODS:
        for seed_dir in sorted((root / method).glob("seed_*")) + sorted((root / method).glob("stack_*")):
            first = seed_dir.name.split("_")[1].split("x")[0]
            for run in read_runs(seed_dir):
                seed = first if run["group"] is None else f"{first}.{run['group']}"
                results.setdefault(method, []).append(run | {"seed": seed})
    figures = output.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    rows = []
    baselines: dict[str, tuple[float, int]] = {}  # SAC method -> (median steps to solve, steps evaluated)
    lower_baselines: dict[str, tuple[float, int]] = {}  # the same at LOWER_BAR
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
        solved, median = steps_to_reach(runs, THRESHOLD)
        reached, lower_median = steps_to_reach(runs, LOWER_BAR)
        cap = max(run["steps"][-1] for run in runs)
        if method in BASELINES:
            baselines[method] = (median, cap)
            lower_baselines[method] = (lower_median, cap)
        rows.append((method, runs, solved, median, reached, lower_median))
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
        "| method | seeds | steps to solve per seed | median | "
        + "".join(f"ratio to {LABELS[b]} | " for b in baselines)
        + "final success (mean) | evaluated up to | wall-clock per run (mean) | device |",
        "|---|---:|---|---:|" + "---:|" * len(baselines) + "---:|---:|---:|---|",
    ]
    for method, runs, solved, median, _, _ in rows:
        per_seed = ", ".join("–" if s is None else f"{s:,}" for s in solved)
        ratios = [ratio_text(median, baseline) for baseline in baselines.values()]
        final = np.mean([run["success"][-1] for run in runs])
        last = max(run["steps"][-1] for run in runs)
        wall = np.mean([run["wall"] for run in runs])
        shown = f"{median:,.0f}" if np.isfinite(median) else "–"
        devices = ", ".join(sorted({run["device"] for run in runs}))
        lines.append(f"| {LABELS[method]} | {len(runs)} | {per_seed} | {shown} | " + "".join(f"{r} | " for r in ratios)
                     + f"{final:.2f} | {last:,} | {wall / 60:.1f} min | {devices} |")
    lines += ["", f"Steps to a rolling success of {LOWER_BAR} (a lower bar than the paper's criterion, for the methods "
              "that do not solve within their cap):", "",
              "| method | per seed | median |" + "".join(f" ratio to {LABELS[b]} |" for b in lower_baselines),
              "|---|---|---:|" + "---:|" * len(lower_baselines)]
    for method, _, _, _, reached, lower_median in rows:
        per_seed = ", ".join("–" if s is None else f"{s:,}" for s in reached)
        shown = f"{lower_median:,.0f}" if np.isfinite(lower_median) else "–"
        lines.append(f"| {LABELS[method]} | {per_seed} | {shown} |"
                     + "".join(f" {ratio_text(lower_median, b)} |" for b in lower_baselines.values()))
    lines += transfer_lines(root)
    lines += ["", "'–': not solved (rolling success < 0.9) within the steps evaluated; the median counts an unsolved "
              "seed as later than every solved one. '< r': that SAC's median seed did not solve within the steps it "
              "was evaluated for, so the ratio is below r. A seed 'a.g' is run g of the stacked process of seed a. "
              "Wall-clock: first to last evaluation of a process (a stacked process trains all its seeds at once).",
              MARKERS[1]]
    section = "\n".join(lines)
    page = output.read_text() if output.exists() else ""
    if MARKERS[0] in page and MARKERS[1] in page:
        head, rest = page.split(MARKERS[0], 1)
        page = head + section + rest.split(MARKERS[1], 1)[1]
    else:
        page = (page.rstrip() + "\n\n" if page else "# Results\n\n") + section + "\n"
    output.write_text(page)
    (figures / "cart_stem_contact_comparison.json").write_text(json.dumps(
        {method: [{k: run[k] for k in ("seed", "steps", "success", "returns", "wall", "complete", "device")}
                  for run in runs]
         for method, runs in results.items()}))
    print("\n".join(lines))


if __name__ == "__main__":
    command = tyro.extras.subcommand_cli_from_dict({"run": Run, "report": Report})
    launch(command) if isinstance(command, Run) else write_report(command)
