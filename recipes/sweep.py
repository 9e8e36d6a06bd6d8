"""A hyper-parameter sweep of one method on the comparison runner: update ratio x network width x seed, with early
stopping of hopeless trials, then its table in docs/sweeps.md.

Each trial is the method's recipe (the same command lines as ``recipes/compare.py``) with
``--optim.updates-per-frame U --network.num-cells W``, in its own folder
``<root>/upf_<U>-cells_<W>/seed_<k>/<recipe>/<timestamp>/`` (``tensorboard --logdir <root>`` shows them all). The
trials run on Ray (a local instance of ``--jobs`` CPUs, or ``--address``) or on the local pool, and a trial whose
worker dies resumes from its checkpoint, as in the comparison.

Early stopping (``--stop-at F --stop-below B``): at a trial's first evaluation at or past F x its cap, the runner
averages the success rate of its last 8 evaluations (fewer if fewer were made); under B the trial is stopped there
(its events and last checkpoint are kept, the table marks it). ``--stop-below`` None runs every trial to its cap.

Run:
    python recipes/sweep.py run --task cart_stem_contact --method graph-qp --updates-per-frame 0.1667 0.5 \\
        --num-cells 32 128 --seeds 0 1 --frames 12000
    python recipes/sweep.py report --root runs/sweep_cart_stem_contact_graph-qp
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import cgraph_envs
import numpy as np

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments import methods
from cgraph_trl.experiments.config import RunnerConfig, run_subcommand_cli
from cgraph_trl.experiments.runner import RunSpec, StopRule, latest_run, read_attempts, read_evaluations, run_all
from cgraph_trl.experiments.training import load_task
from cgraph_trl.trainer import TrainerConfig

REPO = Path(__file__).resolve().parents[1]

SWEEP_FILE = "sweep.json"


@dataclasses.dataclass
class Run(RunnerConfig):
    """Launch the trials (the launch options: RunnerConfig's, a run being a trial)."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS or 'package.module:make_task')"""
    method: str = "graph-qp"
    """the method swept, one of recipes/compare.py's (`compare.py list --task <task>` lists them; not sb3, which has
    no --optim.updates-per-frame)"""
    updates_per_frame: list[float] = dataclasses.field(default_factory=lambda: [TrainerConfig.updates_per_frame, 0.5])
    """gradient steps per env step per agent, one trial group per value"""
    num_cells: list[int] = dataclasses.field(default_factory=lambda: [32, 128])
    """hidden widths of every network, one trial group per value"""
    depth: int | None = None
    """hidden layers (None: the recipe's default, 2)"""
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0, 1])
    """seeds of every configuration"""
    frames: int | None = None
    """cap of training env steps of every trial (None: the task's default for the method)"""
    stop_at: float = 0.5
    """fraction of the cap at which a trial is judged"""
    stop_below: float | None = 0.2
    """stop a trial whose mean success over its last 8 evaluations is below this at --stop-at (None: no stop)"""
    stop_poll_s: float = 10.0
    """seconds between two reads of a trial's events for the stop rule"""
    eval_episodes: int | None = None
    """evaluation episodes (None: the recipe's 100)"""
    checkpoint_interval: int | None = None
    """env steps between checkpoints (None: the recipe's 6,000)"""
    root: str | None = None
    """folder of the trials (None: runs/sweep_<task>_<method>)"""
    device: str = "cpu"
    """device of every trial"""


@dataclasses.dataclass
class Report:
    """Write the sweep's table."""

    root: str
    """folder written by the run command"""
    output: str = "docs/sweeps.md"
    """markdown page: the part between this sweep's markers is replaced, the rest kept"""
    machine: str = ""
    """where the trials ran (default: platform.platform())"""
    command: str = ""
    """the run command to quote (default: the one recorded in the sweep's sweep.json)"""


def trial_name(updates_per_frame: float, num_cells: int) -> str:
    return f"upf_{updates_per_frame:.4g}-cells_{num_cells}"


def make_specs(config: Run) -> tuple[Path, list[RunSpec], int]:
    """The trial specs, the sweep root and the cap."""
    task = load_task(config.task, cgraph_envs.make_task)
    methods.check_methods(task, [config.method])
    if config.method == "sb3":
        raise ConfigError("sb3 (Stable-Baselines3) has no --optim.updates-per-frame: sweep a kit method")
    if not 0 < config.stop_at <= 1:
        raise ConfigError(f"--stop-at is a fraction of the cap in (0, 1], got {config.stop_at}")
    for name, values in (("--updates-per-frame", config.updates_per_frame), ("--num-cells", config.num_cells),
                         ("--seeds", config.seeds)):
        if not values or len(set(values)) != len(values):
            raise ConfigError(f"{name} must be distinct and non-empty, got {values}")
    cap = config.frames or methods.default_frames(task)[config.method]
    root = Path(config.root).resolve() if config.root else REPO / "runs" / f"sweep_{task.name}_{config.method}"
    stop = StopRule(at_frames=int(config.stop_at * cap), below=config.stop_below, window=methods.WINDOW,
                    poll_s=config.stop_poll_s) \
        if config.stop_below is not None else None
    specs = []
    for seed in config.seeds:
        for updates in config.updates_per_frame:
            for cells in config.num_cells:
                script, args = methods.method_args(task, config.method, [seed], frames=cap, device=config.device,
                                           num_cells=cells, depth=config.depth, eval_episodes=config.eval_episodes,
                                           checkpoint_interval=config.checkpoint_interval,
                                           updates_per_frame=updates)
                folder = root / trial_name(updates, cells) / f"seed_{seed}"
                specs.append(RunSpec(name=f"{folder.parent.name}/{folder.name}", folder=str(folder), script=script,
                                     args=args, cpus=config.cpus_per_run, gpus=config.gpus_per_run,
                                     nice=config.nice, stop=stop, repo=str(REPO)))
    return root, specs, cap


def launch(config: Run) -> int:
    root, specs, cap = make_specs(config)
    if config.dry_run:
        for spec in specs:
            print(f"{spec.name}: python {spec.script} {' '.join(spec.args)} --logger.root {spec.folder}")
        return 0
    root.mkdir(parents=True, exist_ok=True)
    (root / SWEEP_FILE).write_text(json.dumps({
        "task": config.task, "method": config.method, "cap": cap, "seeds": config.seeds,
        "updates_per_frame": config.updates_per_frame, "num_cells": config.num_cells, "depth": config.depth,
        "stop_at": config.stop_at, "stop_below": config.stop_below, "window": methods.WINDOW,
        "command": "python recipes/sweep.py run " + " ".join(sys.argv[2:]), "started": time.strftime("%Y-%m-%d"),
    }, indent=1))
    started = time.monotonic()
    results = run_all(specs, backend=config.backend, jobs=config.jobs, address=config.address,
                      max_retries=config.max_retries, report=lambda line: print(line, flush=True))
    print(f"sweep of {len(specs)} trials: {time.monotonic() - started:.0f} s", flush=True)
    return int(any(result.status in ("failed", "lost") for result in results))


def read_trial(folder: Path, recipe: str, cap: int, stop_at: float) -> dict | None:
    """One trial's evaluations, how it ended, and its mean success at the decision point."""
    run_dir = latest_run(folder, recipe)
    if run_dir is None:
        return None
    curves = read_evaluations(run_dir).get("eval")
    if not curves:
        return None
    attempts = read_attempts(folder)["attempts"]
    last = attempts[-1] if attempts else {}
    steps, success = curves["steps"], curves["success"]
    index = next((i for i, step in enumerate(steps) if step >= stop_at * cap), None)
    judged = float(np.mean(success[max(0, index + 1 - methods.WINDOW):index + 1])) if index is not None else None
    return {"steps": steps, "success": success, "status": last.get("status", "?"), "judged": judged,
            "wall": curves["wall_times"][-1] - curves["wall_times"][0], "trained": steps[-1],
            "resumed": sum(1 for attempt in attempts[1:] if attempt.get("resumed_from"))}


def write_report(config: Report) -> None:
    root = Path(config.root)
    if not (root / SWEEP_FILE).is_file():
        raise ConfigError(f"{root} is not a sweep folder (no {SWEEP_FILE}): run `python recipes/sweep.py run` first")
    sweep = json.loads((root / SWEEP_FILE).read_text())
    method, cap, stop_at = sweep["method"], sweep["cap"], sweep["stop_at"]
    spec = methods.methods_for(load_task(sweep["task"], cgraph_envs.make_task))[method]
    rows, trained, trials = [], 0, 0
    for updates in sweep["updates_per_frame"]:
        for cells in sweep["num_cells"]:
            runs = []
            for seed in sweep["seeds"]:
                trial = read_trial(root / trial_name(updates, cells) / f"seed_{seed}", spec.recipe, cap, stop_at)
                if trial is not None:
                    runs.append(trial | {"seed": seed})
            if not runs:
                continue
            trained += sum(run["trained"] for run in runs)
            trials += len(runs)
            rows.append((updates, cells, runs))
    if not rows:
        raise ConfigError(f"no trial with evaluations under {root}")
    start, end = f"<!-- sweep:{sweep['task']}:{method}:start -->", f"<!-- sweep:{sweep['task']}:{method}:end -->"
    bar = sweep["stop_below"]
    rule = (f"a trial is stopped when the mean success of its last {sweep['window']} evaluations (fewer if fewer "
            f"were made) at its first evaluation at or past {stop_at:.0%} of the cap ({int(stop_at * cap):,} env "
            f"steps) is below {bar}" if bar is not None else "no early stopping")
    lines = [start, f"## {sweep['task']}, {spec.label}: update ratio x network width", "",
             f"Command (started {sweep['started']}): `{config.command or sweep['command']}`; report: "
             f"`python recipes/sweep.py report --root {config.root}`. Machine: {config.machine or platform.platform()}."
             f" Cap {cap:,} training env steps per trial, depth {sweep['depth'] or 'the recipe default (2)'}, seeds "
             f"{', '.join(map(str, sweep['seeds']))}; early stopping: {rule}.", "",
             "| updates per env step | width | seeds | steps to solve per seed | median | final success per seed | "
             f"mean success at {stop_at:.0%} of the cap per seed | stopped early | env steps trained | "
             "wall-clock per trial (mean) |",
             "|---:|---:|---:|---|---:|---|---|---:|---:|---:|"]
    for updates, cells, runs in rows:
        solved, median = methods.steps_to_reach(runs, methods.THRESHOLD)
        per_seed = ", ".join("–" if step is None else f"{step:,}" for step in solved)
        finals = ", ".join(f"{run['success'][-1]:.2f}" for run in runs)
        judged = ", ".join("–" if run["judged"] is None else f"{run['judged']:.2f}" for run in runs)
        stopped = sum(run["status"] == "stopped-early" for run in runs)
        lines.append(f"| {updates:.4g} | {cells} | {len(runs)} | {per_seed} | "
                     f"{f'{median:,.0f}' if np.isfinite(median) else '–'} | {finals} | {judged} | {stopped} | "
                     f"{sum(run['trained'] for run in runs):,} | "
                     f"{np.mean([run['wall'] for run in runs]) / 60:.1f} min |")
    lines += ["", f"Early stopping trained {trained:,} env steps of the {trials * cap:,} that {trials} trials run to "
              f"their cap would have ({trained / (trials * cap):.0%}). '–': not solved (rolling success "
              f"< {methods.THRESHOLD} over {methods.WINDOW} evaluations) within the steps trained. 'env steps "
              "trained': the last evaluated step of each trial, summed. Wall-clock: first to last evaluation.", end]
    section = "\n".join(lines)
    output = Path(config.output)
    page = output.read_text() if output.exists() else "# Sweeps\n"
    if start in page and end in page:
        head, rest = page.split(start, 1)
        page = head + section + rest.split(end, 1)[1]
    else:
        page = page.rstrip() + "\n\n" + section + "\n"
    output.write_text(page)
    print(section)


def main() -> None:
    run_subcommand_cli({"run": (Run, launch), "report": (Report, write_report)}, prog="sweep.py")


if __name__ == "__main__":
    main()
