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

__all__ = ["METHODS", "METHOD_TABLE", "THRESHOLD", "WINDOW", "Method", "MethodName", "available_methods",
           "check_methods", "default_frames", "default_methods", "method_args", "steps_to_reach"]


@dataclasses.dataclass(frozen=True)
class Method:
    """A comparison method: a row of :data:`METHOD_TABLE`, a recipe and its flags."""

    name: str
    """the method's name (``compare.py run --methods <name>``)"""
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
    study: str | None = None
    """the page of docs/studies/ whose question the row answers (None: a row of the paper's comparison)"""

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
        external = flags[flags.index("--external") + 1] if "--external" in flags else task.defaults.external
        return external == "sac"


DEMO_FRAMES = 9_600
"""Warm-up env steps of the demonstration methods: 1,200 actions per training env (8), 40 or more episodes each."""
DEMO_FLAGS = ("--collector.warmup", "demonstrator", "--collector.warmup-frames", str(DEMO_FRAMES))
EXPLORE_FLAGS = ("--collector.warmup", "agents", "--collector.warmup-frames", str(DEMO_FRAMES))
"""The same warm-up length played by the agents with a random Evaluator, whose transitions are stored."""
RULE_FLAGS = ("--collector.warmup", "rule", "--collector.warmup-frames", str(DEMO_FRAMES))
"""The same warm-up length, the task's Evaluator rule choosing in half its environments."""
CATEGORICAL = ("--evaluator.policy", "categorical")
"""Evaluators that sample their choice by discrete SAC."""
UPF1 = ("--optim.updates-per-frame", "1")
"""One gradient step per env step per agent (SB3's ratio; the paper's is 1/6)."""
TURN_FLAGS = ("--internal", "turn", "--external", "expert", *UPF1, *EXPLORE_FLAGS)
"""The learned Evaluators over the task's scripted turn and expert options, after the random-Evaluator warm-up."""
TURN_RULE_FLAGS = ("--internal", "turn", "--external", "expert", *UPF1, *CATEGORICAL, *RULE_FLAGS)
"""Those, categorical, after the rule's warm-up."""
UPF1_FLAGS = ("--internal", "sac", "--external", "sac", *UPF1)
"""Every agent learned, one gradient step per env step per agent."""
GRAPH, SAC = "recipes/train_graph.py", "recipes/train_sac.py"
UPDATE_RATIO, SB3_STUDY, CRITICS, RULE_HUBER = ("cart_update_ratio_cpu.md", "cart_sb3_sac.md", "rod_critics.md",
                                                "rod_rule_warmup_huber.md")
TURN, EXPERT, QP = ("internal", "turn"), ("external", "expert"), ("internal", "qp")
METHOD_TABLE = (
    # the paper's comparison: SAC against the graph agent, every agent learned or with the task's offered agents
    Method("sac", SAC, ("--preset", "same-settings"), "SAC", "sac"),
    Method("graph", GRAPH, ("--internal", "sac", "--external", "sac"), "graph (SAC internal)", "graph"),
    Method("graph-qp", GRAPH, ("--internal", "qp"), "graph + QP", "graph", QP),
    Method("graph-expert", GRAPH, ("--external", "expert"), "graph + expert", "graph", EXPERT),
    # the SAC baselines' settings and Stable-Baselines3 itself
    Method("sac-sb3", SAC, ("--preset", "sb3"), "SAC (SB3 settings)", "sac", study=SB3_STUDY),
    Method("sac-sb3-terminal", SAC, ("--preset", "sb3", "--timeouts-terminal"),
           "SAC (SB3 settings, terminal time-outs)", "sac", study="cart_paper_width_method_ratio.md"),
    Method("sac-sb3-defaults", SAC, ("--preset", "sb3-defaults"), "SAC (SB3 defaults)", "sac", study=SB3_STUDY),
    Method("sb3", "recipes/train_sb3_sac.py", (), "Stable-Baselines3 SAC", "sac", study=SB3_STUDY),
    Method("sac-no-distance", SAC, ("--preset", "same-settings", "--env.options", "distance_term=false"),
           "SAC (no distance term)", "sac", ("env_option", "distance_term"), study="rod_sac_baselines.md"),
    # CartStemContact: the update ratio, the learning rate, critic layer norm, the rule's warm-up
    Method("graph-upf1", GRAPH, UPF1_FLAGS, "graph (SAC internal, 1 update per env step)", "graph",
           study=UPDATE_RATIO),
    Method("graph-upf1-lr3e-4", GRAPH, (*UPF1_FLAGS, "--optim.lr", "3e-4"),
           "graph (SAC internal, 1 update per env step, lr 3e-4)", "graph", study=UPDATE_RATIO),
    Method("graph-upf1-lr3e-4-ln", GRAPH, (*UPF1_FLAGS, "--optim.lr", "3e-4", "--network.critic-layer-norm"),
           "graph (SAC internal, 1 update per env step, lr 3e-4, critic layer norm)", "graph",
           study="cart_critic_layer_norm.md"),
    Method("graph-upf1-rule-warmup", GRAPH, (*UPF1_FLAGS, *RULE_FLAGS),
           "graph (SAC internal, 1 update per env step, rule warm-up)", "graph", evaluator_rule=True,
           study="cart_free_goals.md"),
    Method("graph-qp-upf1", GRAPH, ("--internal", "qp", *UPF1), "graph + QP (1 update per env step)", "graph", QP,
           study=UPDATE_RATIO),
    # RodManipulator: the Evaluators over the scripted turn, their policy, critics and warm-up
    Method("graph-turn", GRAPH, TURN_FLAGS, "graph + scripted turn", "graph", TURN,
           study="rod_evaluators_scripted_turn.md"),
    Method("graph-turn-categorical", GRAPH, (*TURN_FLAGS, *CATEGORICAL),
           "graph + scripted turn (categorical Evaluators)", "graph", TURN, study="rod_categorical_evaluators.md"),
    Method("graph-turn-categorical-clipped", GRAPH,
           (*TURN_FLAGS, *CATEGORICAL, "--env.options", "clip_angle_reward=true"),
           "graph + scripted turn (categorical Evaluators, clipped reward)", "graph",
           ("env_option", "clip_angle_reward"), study=CRITICS),
    Method("graph-turn-categorical-smdp", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--option-discount", "smdp"),
           "graph + scripted turn (categorical Evaluators, SMDP discount)", "graph", TURN, study=CRITICS),
    Method("graph-turn-categorical-twin-mean", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--evaluator.target-twins", "mean"),
           "graph + scripted turn (categorical Evaluators, twin-mean target)", "graph", TURN, study=CRITICS),
    Method("graph-turn-categorical-huber", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--evaluator.critic-loss", "huber"),
           "graph + scripted turn (categorical Evaluators, Huber critics)", "graph", TURN, study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup", GRAPH, TURN_RULE_FLAGS,
           "graph + scripted turn (categorical Evaluators, rule warm-up)", "graph", TURN, evaluator_rule=True,
           study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup-huber", GRAPH, (*TURN_RULE_FLAGS, "--evaluator.critic-loss", "huber"),
           "graph + scripted turn (categorical Evaluators, rule warm-up, Huber critics)", "graph", TURN,
           evaluator_rule=True, study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup-slow-critic", GRAPH, (*TURN_RULE_FLAGS, "--evaluator.critic-lr", "3e-5"),
           "graph + scripted turn (categorical Evaluators, rule warm-up, critic lr 3e-5)", "graph", TURN,
           evaluator_rule=True, study=RULE_HUBER),
    Method("graph-expert-categorical-rule-warmup-huber", GRAPH,
           ("--external", "expert", *UPF1, *CATEGORICAL, *RULE_FLAGS, "--evaluator.critic-loss", "huber"),
           "graph + expert (SAC internal, categorical Evaluators, rule warm-up, Huber critics)", "graph", EXPERT,
           evaluator_rule=True, study=RULE_HUBER),
    # RodManipulator: the demonstrator's warm-up
    Method("sac-sb3-defaults-demo", SAC, ("--preset", "sb3-defaults", *DEMO_FLAGS),
           "SAC (SB3 defaults, demonstrations)", "sac", demonstrator=True, study="rod_demonstrations.md"),
    Method("graph-expert-demo", GRAPH, ("--external", "expert", *DEMO_FLAGS), "graph + expert (demonstrations)",
           "graph", EXPERT, demonstrator=True, study="rod_demonstrations.md"),
)
"""Every comparison method, one row each: the paper's rows first, then each study's rows with the page of
docs/studies/ they belong to."""
METHODS = {method.name: method for method in METHOD_TABLE}
MethodName = Literal[tuple(METHODS)]
"""The method names, as a type the recipes' command lines accept."""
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
    """The paper's rows (no ``study``) that the task offers: sac, graph, and the graph methods of its agents."""
    why = available_methods(task)
    return [method.name for method in METHOD_TABLE if method.study is None and why[method.name] is None]


def default_frames(task) -> dict[str, int]:
    """Cap of training env steps per method: the task's ``total_frames`` for the graph methods, its
    ``sac_total_frames`` for the SAC ones (:class:`~cgraph_trl.task.RecipeDefaults`)."""
    graph, sac = task.defaults.total_frames, task.defaults.sac_total_frames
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
