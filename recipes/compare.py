"""Compare the methods on a task over seeds: run them (on Ray, or a local process pool), then write the comparison
section of docs/results.md.

Methods: the kit's rows (``cgraph_trl.experiments.methods.METHOD_TABLE``) and the task's study rows
(``GraphTask.methods``, e.g. ``envs/rod_manipulator/study_methods.py``, each naming its page of docs/studies/); ``list
--task <task>`` lists them. Each is a recipe of this folder and its flags (same simulator, same evaluation, 100 fixed
episodes every 600 env steps). The paper's rows come first: ``sac`` (``train_sac.py --preset same-settings``, the
internal agents' settings), ``graph`` (``train_graph.py --internal sac --external sac``, every agent learned),
``graph-qp`` (``--internal qp``) and ``graph-expert`` (``--external expert``) where the task offers those agents;
``run`` without ``--methods`` runs them.

Every run is one recipe process with its own folder ``<root>/<method>/seed_<k>/`` (``stack_<k>x<G>/`` for G stacked
seeds: SAC, and the graph methods with SAC external agents and no Evaluator rule), where the recipe writes
``<recipe>/<timestamp>/`` (TensorBoard events, checkpoint.pt, summary.json): ``tensorboard --logdir <root>`` shows
every run. The runner (``cgraph_trl/experiments/runner.py``) launches the recipe as a
subprocess of a Ray task (``--backend ray``, default: a local Ray instance of ``--jobs`` x ``--cpus-per-run``
CPUs, or the cluster at ``--address``) or of a local thread pool (``--backend local``). A run whose worker dies is
retried (``--max-retries``) and resumes from its last checkpoint; ``attempts.json`` in its folder records it and
the report marks it. Docs: docs/cluster.md.

Caps: the graph methods run to the task's ``total_frames`` default, the SAC ones to its ``sac_total_frames``
(``--frames graph-qp=100000 sac=150000`` overrides); a run also stops 8 evaluations after it is solved.

Run:
    python recipes/compare.py list --task rod_manipulator
    python recipes/compare.py run --methods sac graph graph-qp --seeds 0 1 2 3 4
    python recipes/compare.py run --task cart_stem_contact --methods sac --seeds 0 1 2 3 4 --stack 5 \\
        --device cuda:0 --gpus-per-run 0.5 --address auto
    python recipes/compare.py report --task cart_stem_contact
The report reads every run's TensorBoard events (complete or cut by ``--time-limit``) and writes learning curves
(mean and spread over seeds of the rolling mean of 8 evaluations) as ``docs/figures/<task>_learning_curves.png``
and a section ``## <Task>: method comparison`` between ``<!-- comparison:<task>:start/end -->`` in the page:
steps to solve per seed (first step with rolling success >= 0.9), median, ratio to the strongest SAC row, a
lower-bar table (rolling success 0.5), the transfer experiment, wall-clock per run and device.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import re
import sys
import time
import warnings
from pathlib import Path

import cgraph_envs
import numpy as np

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments.config import RunnerConfig, run_subcommand_cli
from cgraph_trl.experiments.methods import (
    THRESHOLD,
    WINDOW,
    available_methods,
    check_methods,
    default_frames,
    default_methods,
    method_args,
    methods_for,
    stackable,
    steps_to_reach,
)
from cgraph_trl.experiments.runner import RunSpec, latest_run, read_evaluations, resume_marks, run_all
from cgraph_trl.experiments.training import load_task
from cgraph_trl.logging import rolling_mean

REPO = Path(__file__).resolve().parents[1]


LOWER_BAR = 0.5
"""A second, lower success bar: where a method never solves within its cap, the steps to reach this one still give a
measured ratio (not the paper's criterion, reported as such)."""


def markers(task: str) -> tuple[str, str]:
    return f"<!-- comparison:{task}:start -->", f"<!-- comparison:{task}:end -->"


def title(task: str) -> str:
    """``cart_stem_contact`` -> ``CartStemContact``."""
    return "".join(word[:1].upper() + word[1:] for word in task.split("_"))


def parse_frames(items: list[str], caps: dict[str, int]) -> dict[str, int]:
    """``caps`` (one per method of the task) with ``method=N`` overrides."""
    caps = dict(caps)
    for item in items:
        name, _, value = item.partition("=")
        if name not in caps or not value.strip().isdigit() or int(value) < 1:
            raise ConfigError(f"--frames takes method=N with a method of {list(caps)} and N >= 1, got {item!r}")
        caps[name] = int(value)
    return caps


def run_folder(root: Path, method: str, seeds: list[int]) -> Path:
    """``<root>/<method>/seed_<k>`` for one seed, ``<root>/<method>/stack_<k>x<G>`` for G stacked seeds."""
    tag = f"seed_{seeds[0]}" if len(seeds) == 1 else f"stack_{seeds[0]}x{len(seeds)}"
    return root / method / tag


@dataclasses.dataclass
class Run(RunnerConfig):
    """Launch the runs."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS or 'package.module:make_task')"""
    methods: list[str] | None = None
    """methods to run (None: sac, graph, and graph-qp / graph-expert where the task offers them); the task's are
    listed by `compare.py list --task <task>`"""
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4])
    """seeds of every method"""
    root: str | None = None
    """folder of the runs: <root>/<method>/seed_<k>/<recipe>/<timestamp>/ (None: runs/compare_<task>); on a
    cluster, a path on storage that every node mounts at the same place"""
    frames: list[str] = dataclasses.field(default_factory=list)
    """caps of training env steps as method=N (default: the task's total_frames for graph methods,
    sac_total_frames for SAC ones)"""
    num_cells: int | None = None
    """hidden width of every network (None: each recipe's default: 128, SB3 defaults 256; the paper: 512)"""
    depth: int | None = None
    """hidden layers of every network (None: each recipe's default, 2; the paper: 3)"""
    eval_episodes: int | None = None
    """evaluation episodes (None: the recipes' 100)"""
    num_envs: int | None = None
    """training environments per run (None: the recipes' 8)"""
    eval_interval: int | None = None
    """env steps between evaluations (None: the recipes' 600)"""
    checkpoint_interval: int | None = None
    """env steps between checkpoints, what a lost worker loses at most (None: the recipes' 6,000)"""
    stack: int = 1
    """seeds trained together in one process, for the methods that stack (SAC; graph with SAC external agents and
    no Evaluator rule); the others run one seed per process"""
    device: str = "cpu"
    """device of every run's simulators and networks (e.g. cuda:0: the card Ray gave the run)"""
    time_limit: float | None = None
    """seconds after which unfinished runs are stopped (events and checkpoints kept: run again to resume them)"""
    rerun_finished: bool = False
    """resume runs whose folder already holds a finished run (default: skip them)"""


@dataclasses.dataclass
class ListMethods:
    """List the task's methods: name, report label, study page, and why the task cannot run it."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS or 'package.module:make_task')"""


@dataclasses.dataclass
class Report:
    """Write the comparison section."""

    task: str = "cart_stem_contact"
    """the task whose runs these are"""
    runs: str | None = None
    """folder written by the run command (None: runs/compare_<task>)"""
    output: str = "docs/results.md"
    """markdown page to write: the part between the task's comparison markers is replaced, the rest kept (the PNG
    and the curve data go under figures/ beside it)"""
    machine: str = ""
    """where the runs ran (written into the page; default: platform.platform())"""
    label: str = ""
    """makes this a section of its own beside the task's (e.g. 'gpu' for runs on another machine): its markers,
    heading and figure files carry the label, so the task's other section stays as it is"""


def default_root(task: str) -> Path:
    return REPO / "runs" / f"compare_{task.replace(':', '_').replace('.', '_')}"


def make_specs(config: Run) -> list[RunSpec]:
    """The runs of ``config``, seed-major (every method's seed 0 first)."""
    task = load_task(config.task, cgraph_envs.make_task)
    methods = list(config.methods) if config.methods is not None else default_methods(task)
    check_methods(task, methods)
    table = methods_for(task)
    if config.stack < 1:
        raise ConfigError(f"--stack must be >= 1, got {config.stack}")
    if len(set(config.seeds)) != len(config.seeds) or not config.seeds:
        raise ConfigError(f"--seeds must be distinct and non-empty, got {config.seeds}")
    caps = parse_frames(config.frames, default_frames(task))
    root = Path(config.root).resolve() if config.root else default_root(task.name)
    queue = []
    for method in methods:
        size = config.stack if stackable(table[method], task) else 1
        queue += [(method, config.seeds[i:i + size]) for i in range(0, len(config.seeds), size)]
    queue.sort(key=lambda item: item[1][0])
    specs = []
    for method, seeds in queue:
        script, args = method_args(task, method, seeds, frames=caps[method], device=config.device,
                                   num_cells=config.num_cells, depth=config.depth,
                                   eval_episodes=config.eval_episodes, eval_interval=config.eval_interval,
                                   checkpoint_interval=config.checkpoint_interval, num_envs=config.num_envs)
        folder = run_folder(root, method, seeds)
        specs.append(RunSpec(name=f"{method}/{folder.name}", folder=str(folder), script=script, args=args,
                             cpus=config.cpus_per_run, gpus=config.gpus_per_run, nice=config.nice, repo=str(REPO)))
    return specs


def launch(config: Run) -> int:
    """Runs every (method, seed); returns the process exit status (1 if a run failed or was lost)."""
    specs = make_specs(config)
    if config.dry_run:
        for spec in specs:
            print(f"{spec.name}: {spec.folder}\n  python {spec.script} {' '.join(spec.args)} --logger.root "
                  f"{spec.folder}")
        return 0
    results = run_all(specs, backend=config.backend, jobs=config.jobs, address=config.address,
                      max_retries=config.max_retries, time_limit=config.time_limit,
                      rerun_finished=config.rerun_finished, report=lambda line: print(line, flush=True))
    return int(any(result.status in ("failed", "lost") for result in results))


def list_methods(config: ListMethods) -> None:
    """Prints one line per method of the task: name, label, study page, and why the task cannot run it."""
    task = load_task(config.task, cgraph_envs.make_task)
    why = available_methods(task)
    for name, method in methods_for(task).items():
        study = f" [docs/studies/{method.study}]" if method.study else ""
        print(f"{name}: {method.label}{study}" + (f" (unavailable: {why[name]})" if why[name] else ""))


# ---------------------------------------------------------------------------------------------- report
def read_runs(folder: Path, recipe: str, methods: dict) -> list[dict]:
    """Evaluation curves, wall clock, device and resume marks of the run(s) of one (method, seed) folder: one run,
    or each group of a stacked process (with ``"group"`` set); ``methods``: the task's, by name."""
    run_dir = latest_run(folder, recipe)
    if run_dir is None:
        others = sorted(path.name for path in folder.iterdir() if path.is_dir())
        if others:
            owners = sorted({name for name, method in methods.items() if method.recipe in others})
            print(f"warning: {folder} holds no {recipe} run (it has {others}): skipped; "
                  + (f"runs of {others} belong to method(s) {owners}: move them to "
                     f"{folder.parent.parent}/<method>/{folder.name}" if owners else "not a run of this runner"),
                  file=sys.stderr)
        return []
    config = json.loads((run_dir / "config.json").read_text())
    device = config.get("env", {}).get("device", "?")
    complete = (run_dir / "summary.json").is_file()
    marks = resume_marks(folder)
    runs = []
    for prefix, curves in read_evaluations(run_dir).items():
        group = int(prefix.rsplit("_", 1)[1]) if prefix.startswith("eval/group_") else None
        walls = curves["wall_times"]
        runs.append({"steps": curves["steps"], "success": curves["success"], "returns": curves["returns"],
                     "final": curves["final"], "wall": walls[-1] - walls[0], "complete": complete, "group": group,
                     "device": device, "resumed": marks})
    return runs


def collect(root: Path, methods: dict) -> dict[str, list[dict]]:
    """Every method's runs under ``root`` (``methods``: the task's, by name; seed folders in seed order), each with
    its ``"seed"`` name."""
    results: dict[str, list[dict]] = {}
    for method, spec in methods.items():
        folders = [path for path in (root / method).glob("*_*") if path.is_dir()
                   and path.name.split("_", 1)[0] in ("seed", "stack")]
        folders.sort(key=lambda path: (int(path.name.split("_", 1)[1].split("x")[0]), path.name))
        for folder in folders:
            first = folder.name.split("_", 1)[1].split("x")[0]
            for run in read_runs(folder, spec.recipe, methods):
                seed = first if run["group"] is None else f"{first}.{run['group']}"
                results.setdefault(method, []).append(run | {"seed": seed})
    return results


def swap_labels(task) -> dict[str, str]:
    """Labels of the transfer experiment's swaps, from the task's ``transfer_swaps`` default and node names."""
    labels = {}
    offers = list(task.internal_agents) or ["offered agent"]
    for key, nodes in (task.defaults.transfer_swaps or {}).items():
        agent = next((offer for offer in offers if key.startswith(offer)), offers[0])
        names = [f"{node} ({task.node_names[node]})" for node in nodes]
        where = "every node" if len(nodes) == task.num_nodes else \
            f"node{'s' if len(nodes) > 1 else ''} {', '.join(names)}"
        labels[key] = f"{agent} in {where}"
    return labels


def transfer_lines(root: Path, task) -> list[str]:
    """The transfer experiment of every finished graph (SAC internal) run, from its summary.json: the change of mean
    return when its internal agents are swapped for the task's offered agents, per seed and on average."""
    results, episodes, recipe = {}, set(), methods_for(task)["graph"].recipe
    for folder in sorted((root / "graph").glob("seed_*")):
        run_dir = latest_run(folder, recipe)
        summary_file = run_dir / "summary.json" if run_dir else None
        if summary_file is None or not summary_file.is_file():
            continue
        summary = json.loads(summary_file.read_text())
        if "transfer" in summary:
            results[summary["seed"]] = summary["transfer"] | {"frames": summary["frames"],
                                                               "success": summary["final_success_rate"]}
            episodes.add(json.loads((run_dir / "config.json").read_text()).get("transfer_episodes", 1000))
    if not results:
        return []
    seeds = sorted(results)
    labels = swap_labels(task)
    keys = [key for key in results[seeds[0]] if key not in ("learned", "frames", "success")
            and all(key in results[seed] for seed in seeds)]
    count = " or ".join(f"{n:,}" for n in sorted(episodes))
    lines = ["", f"Transfer (graph with SAC internal agents, each seed's final agent, {count} fixed episodes): "
             "change of the mean return when the internal agents of the listed nodes are replaced by the agent the "
             "task offers (Selector, Evaluators, external agents unchanged).", "",
             "| swap | " + " | ".join(f"seed {seed}" for seed in seeds) + " | mean | mean of \\|change\\| |",
             "|---|" + "---:|" * (len(seeds) + 2),
             "| (trained env steps; own success rate) | " + " | ".join(
                 f"{results[seed]['frames']:,}; {results[seed]['success']:.2f}" for seed in seeds) + " | | |"]
    for key in keys:
        changes = [results[seed][key]["return_change_percent"] for seed in seeds]
        lines.append(f"| {labels.get(key, key)} | " + " | ".join(f"{c:+.2f} %" for c in changes)
                     + f" | {np.mean(changes):+.2f} % | {np.mean(np.abs(changes)):.2f} % |")
    return lines


def natural_key(text: str) -> list:
    """Sort key that orders the numbers inside a name by value ("90-180" before "180-270")."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def final_metric_lines(results: dict[str, list[dict]], task) -> list[str]:
    """A table of each method's last evaluation (mean over its seeds): success by goal class and the task's episode
    metrics (``GraphTask.metric_names``), one row per quantity; none when the task has neither."""
    classes = {key for runs in results.values() for run in runs for key in run.get("final", {})
               if key.startswith("success_by_goal/")}
    names = sorted(classes, key=natural_key) + list(task.metric_names or ())
    if not names:
        return []
    methods, table = list(results), methods_for(task)
    lines = ["", "Last evaluation of each run (mean over its seeds; '–': not logged, e.g. no solved episode to "
             "average over):", "", "| quantity | " + " | ".join(table[m].label for m in methods) + " |",
             "|---|" + "---:|" * len(methods)]
    for name in names:
        cells = []
        for method in methods:
            values = [run["final"][name] for run in results[method] if name in run.get("final", {})]
            cells.append(f"{np.mean(values):.3g}" if values else "–")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def ratio_text(median: float, baseline: tuple[float, int]) -> str:
    """median / the baseline's median; a bound "< r" when the baseline's median seed never got there within the
    steps it was evaluated for; "–" when this method's median did not."""
    base_median, base_cap = baseline
    if not np.isfinite(median):
        return "–"
    if np.isfinite(base_median):
        return f"{median / base_median:.2f}"
    return f"< {median / base_cap:.2f}"


def final_rolling(runs: list[dict]) -> float:
    """Mean over seeds of the last rolling success (the last value when a run has fewer than WINDOW evaluations)."""
    return float(np.mean([np.mean(run["success"][-WINDOW:]) for run in runs]))


def strongest(rows: dict[str, dict], key: str) -> tuple[str, str] | None:
    """The strongest SAC row for the ratios of the ``key`` median (``"median"``: 0.9 bar; ``"lower_median"``): the
    smallest finite median; when none is finite, the smallest median at the lower bar (for the 0.9 bar); when none
    of those either, the highest final rolling success (ties: the longest evaluated). Returns (method, why)."""
    if not rows:
        return None
    finite = {method: row[key] for method, row in rows.items() if np.isfinite(row[key])}
    bar = THRESHOLD if key == "median" else LOWER_BAR
    if finite:
        best = min(finite, key=finite.get)
        return best, f"the SAC row with the smallest median steps to a rolling success of {bar}"
    lower = {method: row["lower_median"] for method, row in rows.items() if np.isfinite(row["lower_median"])}
    if key == "median" and lower:
        best = min(lower, key=lower.get)
        return best, (f"no SAC row solves within its cap, so the strongest is the one with the smallest median "
                      f"steps to the lower bar ({LOWER_BAR})")
    best = max(rows, key=lambda method: (rows[method]["final"], rows[method]["cap"]))
    return best, (f"no SAC row reaches a rolling success of {bar if key == 'lower_median' else LOWER_BAR}, so the "
                  "strongest is the one with the highest final rolling success")


def seed_list(values: list[int | None], runs: list[dict]) -> str:
    """Per-seed steps ('–' unsolved) with the resume marks."""
    items = []
    for value, run in zip(values, runs, strict=True):
        mark = ("†" if run["resumed"]["lost_worker"] else "") + ("‡" if run["resumed"]["later_invocation"] else "")
        items.append(("–" if value is None else f"{value:,}") + mark)
    return ", ".join(items)


def write_report(config: Report) -> None:
    """Aggregates the runs into learning curves (PNG) and the task's markdown section."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = load_task(config.task, cgraph_envs.make_task)
    name = f"{task.name}_{config.label}" if config.label else task.name
    heading = f"{title(task.name)} ({config.label})" if config.label else title(task.name)
    root = Path(config.runs) if config.runs else default_root(task.name)
    output = Path(config.output)
    table = methods_for(task)
    results = collect(root, table)
    if not results:
        raise ConfigError(f"no run with evaluations under {root}: run `python recipes/compare.py run --task {name}`")
    figures = output.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    rows = []
    baselines: dict[str, dict] = {}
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
            line, = axis.plot(steps, mean, label=f"{table[method].label} ({len(runs)} seeds)")
            axis.fill_between(steps, mean - spread, mean + spread, alpha=0.2)
            # each evaluation's mean over seeds, faint: the curve of a run shorter than a window has no line
            axis.plot(steps, np.mean(np.array(padded, dtype=float), 0), ".", color=line.get_color(), alpha=0.35)
        solved, median = steps_to_reach(runs, THRESHOLD)
        reached, lower_median = steps_to_reach(runs, LOWER_BAR)
        cap = max(run["steps"][-1] for run in runs)
        if table[method].family == "sac":
            baselines[method] = {"median": median, "lower_median": lower_median, "cap": cap,
                                 "final": final_rolling(runs)}
        rows.append((method, runs, solved, median, reached, lower_median))
    axes[0].axhline(THRESHOLD, color="grey", lw=0.8, ls="--")
    axes[0].set_ylabel(f"success rate (line: rolling {WINDOW}; dots: each evaluation)")
    axes[1].set_ylabel(f"return (rolling {WINDOW}; dots: each evaluation)")
    axes[1].set_xlabel("training env steps")
    axes[0].set_title(f"{heading}: method comparison")
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(figures / f"{name}_learning_curves.png", dpi=120)
    plt.close(figure)

    best = strongest(baselines, "median")
    best_lower = strongest(baselines, "lower_median")

    def against(value: float, choice: tuple[str, str] | None, key: str) -> str:
        if choice is None:
            return ""
        row = baselines[choice[0]]
        return f" {ratio_text(value, (row[key], row['cap']))} |"

    start, end = markers(name)
    runs_arg = (f" --runs {config.runs}" if config.runs else "") + (f" --label {config.label}" if config.label else "")
    lines = [
        start,
        f"## {heading}: method comparison",
        "",
        f"Machine: {config.machine or platform.platform()}. Written by `python recipes/compare.py report --task "
        f"{task.name}{runs_arg}` on {time.strftime('%Y-%m-%d')}.",
        "",
        f"![learning curves](figures/{name}_learning_curves.png)",
        "",
    ]
    if best is not None:
        lines += [f"Ratios are to the strongest SAC row, **{table[best[0]].label}**: {best[1]}.", ""]
    lines += [
        "| method | seeds | steps to solve per seed | median |"
        + (f" ratio to {table[best[0]].label} |" if best else "")
        + " final success (mean) | evaluated up to | wall-clock per run (mean) | device |",
        "|---|---:|---|---:|" + ("---:|" if best else "") + "---:|---:|---:|---|",
    ]
    for method, runs, solved, median, _, _ in rows:
        final = np.mean([run["success"][-1] for run in runs])
        last = max(run["steps"][-1] for run in runs)
        wall = np.mean([run["wall"] for run in runs])
        shown = f"{median:,.0f}" if np.isfinite(median) else "–"
        devices = ", ".join(sorted({run["device"] for run in runs}))
        lines.append(f"| {table[method].label} | {len(runs)} | {seed_list(solved, runs)} | {shown} |"
                     + against(median, best, "median")
                     + f" {final:.2f} | {last:,} | {wall / 60:.1f} min | {devices} |")
    lines += ["", f"Steps to a rolling success of {LOWER_BAR} (a lower bar than the paper's criterion, for the methods "
              "that do not solve within their cap)"
              + (f"; ratios to the strongest SAC row at this bar, **{table[best_lower[0]].label}** "
                 f"({best_lower[1]})" if best_lower else "") + ":", "",
              "| method | per seed | median |" + (f" ratio to {table[best_lower[0]].label} |" if best_lower else ""),
              "|---|---|---:|" + ("---:|" if best_lower else "")]
    for method, runs, _, _, reached, lower_median in rows:
        shown = f"{lower_median:,.0f}" if np.isfinite(lower_median) else "–"
        lines.append(f"| {table[method].label} | {seed_list(reached, runs)} | {shown} |"
                     + against(lower_median, best_lower, "lower_median"))
    lines += final_metric_lines(results, task)
    lines += transfer_lines(root, task)
    resumed = any(run["resumed"]["lost_worker"] or run["resumed"]["later_invocation"]
                  for runs in results.values() for run in runs)
    lines += ["", "'–': not solved (rolling success < 0.9) within the steps evaluated; the median counts an unsolved "
              "seed as later than every solved one. '< r': that SAC row's median seed did not get there within the "
              "steps it was evaluated for, so the ratio is below r. A seed 'a.g' is run g of the stacked process of "
              "seed a. Wall-clock: first to last evaluation of a process (a stacked process trains all its seeds at "
              "once)."
              + (" † resumed after a lost worker (from its last checkpoint; its folder's attempts.json has the "
                 "attempts); ‡ resumed by a later `run` (after a time limit or a stopped runner); a resumed run's "
                 "wall-clock includes the time it was down." if resumed else ""),
              end]
    section = "\n".join(lines)
    page = output.read_text() if output.exists() else ""
    opening, closing = markers(name)
    if opening in page and closing in page:
        head, rest = page.split(opening, 1)
        page = head + section + rest.split(closing, 1)[1]
    else:
        page = (page.rstrip() + "\n\n" if page else "# Results\n\n") + section + "\n"
    output.write_text(page)
    (figures / f"{name}_comparison.json").write_text(json.dumps(
        {method: [{k: run[k] for k in ("seed", "steps", "success", "returns", "wall", "complete", "device",
                                       "resumed")}
                  for run in runs]
         for method, runs in results.items()}))
    print("\n".join(lines))


def main() -> None:
    run_subcommand_cli({"run": (Run, launch), "list": (ListMethods, list_methods), "report": (Report, write_report)},
                       prog="compare.py")


if __name__ == "__main__":
    main()
