"""The comparison methods: each a recipe of the repository and the flags that make it, what a task must offer to
run it, and the command line of one run (the rows of ``recipes/compare.py`` and the methods ``recipes/sweep.py``
sweeps).

A method names recipes and agent kinds (``qp``, ``expert``, ``turn``), never an environment: whether a task runs it
is read from the task's :class:`~cgraph_trl.task.GraphTask` (its offered agents, env options, demonstrator and
Evaluator rule).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np

from cgraph_trl.errors import ConfigError
from cgraph_trl.evaluation import steps_to_solve
from cgraph_trl.experiments.extras import is_installed
from cgraph_trl.experiments.runner import kit_checkout

__all__ = ["METHODS", "THRESHOLD", "WINDOW", "Method", "MethodName", "available_methods", "check_methods",
           "default_frames", "default_methods", "method_args", "steps_to_reach"]


@dataclasses.dataclass(frozen=True)
class Method:
    """A comparison method: a recipe and its flags."""

    script: str
    """the recipe, relative to the repository"""
    flags: tuple[str, ...]
    """its flags that make this method"""
    label: str
    """the row name in the report"""
    family: Literal["sac", "graph"]
    """SAC baselines (one-node, capped at the task's sac_total_frames) or graph agents (total_frames)"""
    needs: tuple[str, str] | None = None
    """(role, agent) the task must offer: ("internal", "qp"), ("external", "expert"); or ("env_option", name): an
    env option the task must have"""
    demonstrator: bool = False
    """the warm-up plays the task's demonstrator (the task must offer one)"""
    evaluator_rule: bool = False
    """the warm-up's Evaluator choices are partly the task's Evaluator rule's (the task must offer one)"""

    @property
    def recipe(self) -> str:
        return Path(self.script).stem

    def stackable(self, task) -> bool:
        """Trains several seeds in one process (``--stack G``) on ``task``: the SAC baselines, and the graph methods
        whose agents read no node number (SAC external agents, no Evaluator rule; ``train_graph.py --stack``)."""
        if self.recipe == "train_sac":
            return True
        if self.recipe != "train_graph" or self.evaluator_rule:
            return False
        flags = list(self.flags)
        external = flags[flags.index("--external") + 1] if "--external" in flags else task.default("external", "sac")
        return external == "sac"


DEMO_FRAMES = 9_600
"""Warm-up env steps of the demonstration methods: 1,200 actions per training env (8), 40 or more episodes each."""
DEMO_FLAGS = ("--collector.warmup", "demonstrator", "--collector.warmup-frames", str(DEMO_FRAMES))
EXPLORE_FLAGS = ("--collector.warmup", "agents", "--collector.warmup-frames", str(DEMO_FRAMES))
"""The same warm-up length played by the agents with a random Evaluator, whose transitions are stored."""
TURN_AGENT_FLAGS = ("--internal", "turn", "--external", "expert", "--optim.updates-per-frame", "1")
"""The learned Evaluators over the task's scripted turn and expert options, one update per env step."""
TURN_FLAGS = (*TURN_AGENT_FLAGS, *EXPLORE_FLAGS)
"""Those, after the warm-up played by the agents with a random Evaluator."""
RULE_WARMUP = ("--evaluator", "categorical", "--collector.warmup", "rule",
               "--collector.warmup-frames", str(DEMO_FRAMES))
"""Categorical Evaluators, the task's Evaluator rule choosing in half the warm-up's environments."""
RULE_WARMUP_FLAGS = (*TURN_AGENT_FLAGS, *RULE_WARMUP)
"""``graph-turn-categorical`` with that warm-up."""
UPF1_FLAGS = ("--internal", "sac", "--external", "sac", "--optim.updates-per-frame", "1")
"""Every agent learned, one gradient step per env step per agent (SB3's ratio; the paper's is 1/6)."""
METHODS = {
    "sac": Method("recipes/train_sac.py", ("--preset", "same-settings"), "SAC", "sac"),
    "sac-sb3": Method("recipes/train_sac.py", ("--preset", "sb3"), "SAC (SB3 settings)", "sac"),
    "sac-sb3-terminal": Method("recipes/train_sac.py", ("--preset", "sb3", "--timeouts-terminal"),
                               "SAC (SB3 settings, terminal time-outs)", "sac"),
    "sac-sb3-defaults": Method("recipes/train_sac.py", ("--preset", "sb3-defaults"), "SAC (SB3 defaults)", "sac"),
    "sac-no-distance": Method("recipes/train_sac.py", ("--preset", "same-settings", "--env.options",
                                                       "distance_term=false"),
                              "SAC (no distance term)", "sac", ("env_option", "distance_term")),
    "sb3": Method("recipes/train_sb3_sac.py", (), "Stable-Baselines3 SAC", "sac"),
    "graph": Method("recipes/train_graph.py", ("--internal", "sac", "--external", "sac"), "graph (SAC internal)",
                    "graph"),
    "graph-upf1": Method("recipes/train_graph.py", UPF1_FLAGS, "graph (SAC internal, 1 update per env step)", "graph"),
    "graph-upf1-lr3e-4": Method("recipes/train_graph.py", (*UPF1_FLAGS, "--optim.lr", "3e-4"),
                                "graph (SAC internal, 1 update per env step, lr 3e-4)", "graph"),
    "graph-upf1-lr3e-4-ln": Method("recipes/train_graph.py", (*UPF1_FLAGS, "--optim.lr", "3e-4",
                                                              "--network.critic-layer-norm"),
                                   "graph (SAC internal, 1 update per env step, lr 3e-4, critic layer norm)", "graph"),
    "graph-upf1-rule-warmup": Method(
        "recipes/train_graph.py", (*UPF1_FLAGS, "--collector.warmup", "rule", "--collector.warmup-frames",
                                   str(DEMO_FRAMES)),
        "graph (SAC internal, 1 update per env step, rule warm-up)", "graph", evaluator_rule=True),
    "graph-qp": Method("recipes/train_graph.py", ("--internal", "qp"), "graph + QP", "graph", ("internal", "qp")),
    "graph-qp-upf1": Method("recipes/train_graph.py", ("--internal", "qp", "--optim.updates-per-frame", "1"),
                            "graph + QP (1 update per env step)", "graph", ("internal", "qp")),
    "graph-expert": Method("recipes/train_graph.py", ("--external", "expert"), "graph + expert", "graph",
                           ("external", "expert")),
    "graph-turn": Method("recipes/train_graph.py", TURN_FLAGS, "graph + scripted turn", "graph", ("internal", "turn")),
    "graph-turn-categorical": Method("recipes/train_graph.py", (*TURN_FLAGS, "--evaluator", "categorical"),
                                     "graph + scripted turn (categorical Evaluators)", "graph", ("internal", "turn")),
    "graph-turn-categorical-clipped": Method(
        "recipes/train_graph.py",
        (*TURN_FLAGS, "--evaluator", "categorical", "--env.options", "clip_angle_reward=true"),
        "graph + scripted turn (categorical Evaluators, clipped reward)", "graph", ("env_option", "clip_angle_reward")),
    "graph-turn-categorical-smdp": Method(
        "recipes/train_graph.py", (*TURN_FLAGS, "--evaluator", "categorical", "--option-discount", "smdp"),
        "graph + scripted turn (categorical Evaluators, SMDP discount)", "graph", ("internal", "turn")),
    "graph-turn-categorical-twin-mean": Method(
        "recipes/train_graph.py",
        (*TURN_FLAGS, "--evaluator", "categorical", "--optim.evaluator-target-twins", "mean"),
        "graph + scripted turn (categorical Evaluators, twin-mean target)", "graph", ("internal", "turn")),
    "graph-turn-categorical-huber": Method(
        "recipes/train_graph.py", (*TURN_FLAGS, "--evaluator", "categorical", "--optim.evaluator-critic-loss", "huber"),
        "graph + scripted turn (categorical Evaluators, Huber critics)", "graph", ("internal", "turn")),
    "graph-turn-categorical-rule-warmup": Method(
        "recipes/train_graph.py", RULE_WARMUP_FLAGS, "graph + scripted turn (categorical Evaluators, rule warm-up)",
        "graph", ("internal", "turn"), evaluator_rule=True),
    "graph-turn-categorical-rule-warmup-huber": Method(
        "recipes/train_graph.py", (*RULE_WARMUP_FLAGS, "--optim.evaluator-critic-loss", "huber"),
        "graph + scripted turn (categorical Evaluators, rule warm-up, Huber critics)", "graph", ("internal", "turn"),
        evaluator_rule=True),
    "graph-turn-categorical-rule-warmup-slow-critic": Method(
        "recipes/train_graph.py", (*RULE_WARMUP_FLAGS, "--optim.evaluator-critic-lr", "3e-5"),
        "graph + scripted turn (categorical Evaluators, rule warm-up, critic lr 3e-5)", "graph", ("internal", "turn"),
        evaluator_rule=True),
    "graph-expert-categorical-rule-warmup-huber": Method(
        "recipes/train_graph.py", ("--external", "expert", "--optim.updates-per-frame", "1", *RULE_WARMUP,
                                   "--optim.evaluator-critic-loss", "huber"),
        "graph + expert (SAC internal, categorical Evaluators, rule warm-up, Huber critics)", "graph",
        ("external", "expert"), evaluator_rule=True),
    "sac-sb3-defaults-demo": Method("recipes/train_sac.py", ("--preset", "sb3-defaults", *DEMO_FLAGS),
                                    "SAC (SB3 defaults, demonstrations)", "sac", demonstrator=True),
    "graph-expert-demo": Method("recipes/train_graph.py", ("--external", "expert", *DEMO_FLAGS),
                                "graph + expert (demonstrations)", "graph", ("external", "expert"),
                                demonstrator=True),
}
MethodName = Literal["sac", "sac-sb3", "sac-sb3-terminal", "sac-sb3-defaults", "sac-no-distance", "sb3", "graph",
                     "graph-upf1", "graph-upf1-lr3e-4", "graph-upf1-lr3e-4-ln", "graph-upf1-rule-warmup", "graph-qp",
                     "graph-qp-upf1", "graph-expert", "graph-turn",
                     "graph-turn-categorical", "graph-turn-categorical-clipped", "graph-turn-categorical-smdp",
                     "graph-turn-categorical-twin-mean", "graph-turn-categorical-huber",
                     "graph-turn-categorical-rule-warmup",
                     "graph-turn-categorical-rule-warmup-huber", "graph-turn-categorical-rule-warmup-slow-critic",
                     "graph-expert-categorical-rule-warmup-huber", "sac-sb3-defaults-demo", "graph-expert-demo"]
WINDOW, THRESHOLD = 8, 0.9


def available_methods(task) -> dict[str, str | None]:
    """Every method with None when the task offers it, else why not."""
    why = {}
    for name, method in METHODS.items():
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
    unknown = [name for name in methods if name not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method(s) {unknown}; choose from {list(METHODS)}")
    if bad:
        raise ConfigError(f"method(s) not available for task {task.name!r}: {'; '.join(bad)}. Available: "
                          f"{[name for name, reason in why.items() if reason is None]}")


def default_methods(task) -> list[str]:
    """sac, graph, and the graph methods of the agents the task offers."""
    why = available_methods(task)
    return [name for name in ("sac", "graph", "graph-qp", "graph-expert") if why[name] is None]


def default_frames(task) -> dict[str, int]:
    """Cap of training env steps per method: the task's ``total_frames`` for the graph methods, its
    ``sac_total_frames`` for the SAC ones (the recipes' own fallbacks where the task has none)."""
    graph, sac = task.default("total_frames", 100_000), task.default("sac_total_frames", 250_000)
    return {name: graph if method.family == "graph" else sac for name, method in METHODS.items()}


def method_args(task: str, method: str, seeds: list[int], *, frames: int, device: str = "cpu",
                num_cells: int | None = None, depth: int | None = None, eval_episodes: int | None = None,
                eval_interval: int | None = None, checkpoint_interval: int | None = None,
                updates_per_frame: float | None = None, num_envs: int | None = None) -> tuple[str, tuple[str, ...]]:
    """The recipe and flags of one run of ``method`` (``seeds``: one seed, or the stacked seeds of one process).
    A None setting keeps the recipe's (or preset's) own value."""
    spec = METHODS[method]
    args = [*spec.flags, "--task", task, "--seed", str(seeds[0]), "--collector.total-frames", str(frames),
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
