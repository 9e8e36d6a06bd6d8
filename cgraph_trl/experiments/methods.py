"""The comparison methods: each a recipe of the repository and the flags that make it, what a task must offer to
run it, and the command line of one run (the rows of ``recipes/compare.py`` and the methods ``recipes/sweep.py``
sweeps).

The kit's rows (:data:`METHOD_TABLE`) name recipes and agent kinds (``qp``, ``expert``), never an environment; a
task adds the rows of its own studies (:attr:`~cgraph_trl.task.GraphTask.methods`, each with its page of
docs/studies/), and :func:`methods_for` joins the two. Whether a task runs a method is read from its
:class:`~cgraph_trl.task.GraphTask` (its offered agents, env options, demonstrator and Evaluator rule).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cgraph_trl.errors import ConfigError
from cgraph_trl.evaluation import steps_to_solve
from cgraph_trl.experiments.extras import is_installed
from cgraph_trl.experiments.runner import kit_checkout
from cgraph_trl.task import Method

__all__ = ["BASELINE_METHODS", "METHOD_TABLE", "PAPER_METHODS", "THRESHOLD", "WINDOW", "Method", "available_methods",
           "check_methods", "default_frames", "default_methods", "method_args", "methods_for", "stackable",
           "steps_to_reach"]

GRAPH, SAC = "recipes/train_graph.py", "recipes/train_sac.py"
PAPER_METHODS = (
    Method("sac", SAC, ("--preset", "same-settings"), "SAC", "sac"),
    Method("graph", GRAPH, ("--internal", "sac", "--external", "sac"), "graph (SAC internal)", "graph"),
    Method("graph-qp", GRAPH, ("--internal", "qp"), "graph + QP", "graph", ("internal", "qp")),
    Method("graph-expert", GRAPH, ("--external", "expert"), "graph + expert", "graph", ("external", "expert")),
)
"""The paper's comparison: SAC against the graph agent, every agent learned or with the task's offered agents
(``compare.py run`` without ``--methods`` runs those the task offers)."""
BASELINE_METHODS = (
    Method("sac-sb3", SAC, ("--preset", "sb3"), "SAC (SB3 settings)", "sac"),
    Method("sac-sb3-terminal", SAC, ("--preset", "sb3", "--timeouts-terminal"),
           "SAC (SB3 settings, terminal time-outs)", "sac"),
    Method("sac-sb3-defaults", SAC, ("--preset", "sb3-defaults"), "SAC (SB3 defaults)", "sac"),
    Method("sb3", "recipes/train_sb3_sac.py", (), "Stable-Baselines3 SAC", "sac"),
)
"""The SAC baselines' settings and Stable-Baselines3 itself (their studies are environments' pages of
docs/studies/)."""
METHOD_TABLE = PAPER_METHODS + BASELINE_METHODS
"""The kit's methods, one row each: the paper's rows first, then the SAC baselines' settings."""
WINDOW, THRESHOLD = 8, 0.9


def methods_for(task) -> dict[str, Method]:
    """The methods of ``task`` by name: the kit's rows, then the task's own (:attr:`GraphTask.methods`)."""
    table = {method.name: method for method in METHOD_TABLE}
    clash = [method.name for method in task.methods if method.name in table]
    if clash:
        raise ConfigError(f"task {task.name!r} redefines the kit's method(s) {clash}: give its rows names of their own")
    return table | {method.name: method for method in task.methods}


def stackable(method: Method, task) -> bool:
    """``method`` trains several seeds in one process (``--stack G``) on ``task``: the SAC baselines, and the graph
    methods whose agents read no node number (SAC external agents, no Evaluator rule; ``train_graph.py --stack``)."""
    if method.recipe == "train_sac":
        return True
    if method.recipe != "train_graph" or method.evaluator_rule:
        return False
    flags = list(method.flags)
    external = flags[flags.index("--external") + 1] if "--external" in flags else task.defaults.external
    return external == "sac"


def available_methods(task) -> dict[str, str | None]:
    """Every method of the task (:func:`methods_for`) with None when the task offers it, else why not."""
    why = {}
    for name, method in methods_for(task).items():
        reason = None
        if method.needs is not None and method.needs[0] == "env_option":
            options = [field.name for field in dataclasses.fields(task.env_options)] if task.env_options else []
            if method.needs[1] not in options:
                reason = f"task {task.name!r} has no env option {method.needs[1]!r} (its options: {options})"
        elif method.needs is not None:
            role, agent = method.needs
            offers = task.internal_agents if role == "internal" else task.external_agents
            if agent not in offers:
                reason = f"task {task.name!r} offers no {role} agent {agent!r} (its {role} agents: {sorted(offers)})"
        elif name == "sb3":
            if not (kit_checkout() / method.script).is_file():
                reason = f"{method.script} is not in this checkout"
            elif not is_installed("sb3"):
                reason = 'Stable-Baselines3 is not installed: pip install -e ".[sb3]"'
            elif task.gym_id is None:
                reason = f"task {task.name!r} has no Gymnasium face (GraphTask.gym_id)"
        if reason is None and method.demonstrator and getattr(task, "demonstrator", None) is None:
            reason = f"task {task.name!r} offers no demonstrator (GraphTask.demonstrator)"
        if reason is None and method.evaluator_rule and getattr(task, "evaluator_rule", None) is None:
            reason = f"task {task.name!r} offers no Evaluator rule (GraphTask.evaluator_rule)"
        why[name] = reason
    return why


def check_methods(task, methods: list[str]) -> None:
    """Raises ConfigError naming the methods the task does not offer, and the ones it does."""
    why = available_methods(task)
    bad = [f"{name}: {why[name]}" for name in methods if why.get(name)]
    unknown = [name for name in methods if name not in why]
    if unknown:
        raise ConfigError(f"unknown method(s) {unknown} for task {task.name!r}; choose from {list(why)}")
    if bad:
        raise ConfigError(f"method(s) not available for task {task.name!r}: {'; '.join(bad)}. Available: "
                          f"{[name for name, reason in why.items() if reason is None]}")


def default_methods(task) -> list[str]:
    """The paper's rows that the task offers: sac, graph, and the graph methods of its agents."""
    why = available_methods(task)
    return [method.name for method in PAPER_METHODS if why[method.name] is None]


def default_frames(task) -> dict[str, int]:
    """Cap of training env steps per method: the task's ``total_frames`` for the graph methods, its
    ``sac_total_frames`` for the SAC ones (:class:`~cgraph_trl.task.RecipeDefaults`)."""
    graph, sac = task.defaults.total_frames, task.defaults.sac_total_frames
    return {name: graph if method.family == "graph" else sac for name, method in methods_for(task).items()}


def method_args(task, method: str, seeds: list[int], *, frames: int, device: str = "cpu",
                num_cells: int | None = None, depth: int | None = None, eval_episodes: int | None = None,
                eval_interval: int | None = None, checkpoint_interval: int | None = None,
                updates_per_frame: float | None = None, num_envs: int | None = None) -> tuple[str, tuple[str, ...]]:
    """The recipe and flags of one run of ``method``, a method of ``task`` (``seeds``: one seed, or the stacked
    seeds of one process). A None setting keeps the recipe's (or preset's) own value."""
    spec = methods_for(task)[method]
    args = [*spec.flags, "--task", task.name, "--seed", str(seeds[0]), "--collector.total-frames", str(frames),
            "--env.device", device, "--logger.no-progress"]
    if len(seeds) > 1:
        args += ["--stack", str(len(seeds))]
    if spec.recipe == "train_sb3_sac":
        if updates_per_frame is not None:
            raise ConfigError("method sb3 (Stable-Baselines3) has no --optim.updates-per-frame: its ratio is "
                              "--sac.gradient-steps / --sac.train-freq")
        if num_envs is not None:
            raise ConfigError("method sb3 (Stable-Baselines3) trains on one environment: no --num-envs")
        if num_cells is not None or depth is not None:
            args += ["--sac.net-arch", *[str(num_cells or 256)] * (depth or 2)]
    else:
        if num_cells is not None:
            args += ["--network.num-cells", str(num_cells)]
        if depth is not None:
            args += ["--network.depth", str(depth)]
        if updates_per_frame is not None:
            args += ["--optim.updates-per-frame", repr(float(updates_per_frame))]
    for flag, value in (("--env.num-envs", num_envs), ("--env.eval-episodes", eval_episodes),
                        ("--collector.eval-interval", eval_interval),
                        ("--logger.checkpoint-interval", checkpoint_interval)):
        if value is not None:
            args += [flag, str(value)]
    return spec.script, tuple(args)


def steps_to_reach(runs: list[dict], threshold: float) -> tuple[list[int | None], float]:
    """Per-seed steps to a rolling success of ``threshold`` and their median, an unsolved seed counting as later
    than every solved one (so the median is finite while most seeds reach it)."""
    reached = [steps_to_solve(run["steps"], run["success"], window=WINDOW, threshold=threshold) for run in runs]
    return reached, float(np.median([np.inf if step is None else step for step in reached]))
