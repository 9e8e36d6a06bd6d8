"""CartStemContact described to the kit: its graph, Selectors, labels, exploration, QP agent and goal classes.

Three nodes, one per contact configuration: touching the left obstacle, no contact, touching the right one, with
neighbourhoods [[0, 1], [0, 1, 2], [1, 2]] (the paper's graph). The Selectors are the paper's geometric rule on the
observation and the simulated contact label; the learned Selector is trained on the rule's labels of states visited
by the authors' data script's policy (a +-1 action held for 9 actions, then uniform). The task offers the ProxSuite
QP internal agent, which reads the simulator's linearisation, an Evaluator rule for the warm-up, and evaluation
quantities that say where failures come from. See docs/envs/cart_stem_contact.md.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Literal

import torch

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.evaluator import EvaluatorRule
from cgraph_trl.modules.selector import LabelSelector, RuleSelector
from cgraph_trl.task import AgentOffer, GraphTask, HeldSignExploration, RecipeDefaults

from .mdp import OBSTACLE_HALF_DIAGONAL, config_rule
from .study_methods import STUDY_METHODS

__all__ = ["METRIC_NAMES", "CartStemContactOptions", "ContactForGoal", "episode_metrics", "make_task"]

NEIGHBOURS = ((0, 1), (0, 1, 2), (1, 2))
NODE_NAMES = ("left", "free", "right")
FREE_NODE = NODE_NAMES.index("free")
GOAL_CLASS_NAMES = ("behind_left", "behind_right", "free")
REFERENCE_HOLD_STEPS = 9
"""Actions of the held +-1 phase of the authors' data script's exploration policy (drawn at step 0)."""


@dataclasses.dataclass(frozen=True)
class CartStemContactOptions:
    """Environment options of the CartStemContact task (``--env.options key=value``)."""

    reset_mode: Literal["fixed", "sofagym2022"] = "fixed"
    """reset distribution: the fixed clamp, or the authors' code's sign-flip clamp with goal lag
    (docs/envs/cart_stem_contact.md#reset-distribution)"""


def make_env(num_envs: int, *, device: str | torch.device = "cpu", seed: int | None = None,
             features: frozenset[str] = frozenset(), blocks: int = 1, reset_mode: str = "fixed"):
    """A batched ``CartStemContactEnv``. Features: ``"linearisation"`` adds the tip sensitivity (QP agent);
    ``"reset_nonfinite"`` resets a diverged environment inside the step instead of raising (long data runs)."""
    from .env import CartStemContactEnv

    unknown = set(features) - {"linearisation", "reset_nonfinite"}
    if unknown:
        raise ValueError(f"CartStemContact offers the env features 'linearisation' and 'reset_nonfinite', got "
                         f"{sorted(unknown)}")
    return CartStemContactEnv(num_envs, device=device, seed=seed, blocks=blocks, reset_mode=reset_mode,
                              linearisation="linearisation" in features,
                              on_nonfinite="reset" if "reset_nonfinite" in features else "raise")


def rule_selector(env) -> RuleSelector:
    """The paper's geometric rule with the env's own obstacle half-diagonal."""
    half_diagonal = env.sim.params.obstacle_half_diagonal
    return RuleSelector(functools.partial(config_rule, half_diagonal=half_diagonal), in_keys=["observation"],
                        num_nodes=len(NEIGHBOURS))


def contact_selector(env) -> LabelSelector:
    """The simulated contact label (0 left, 1 none, 2 right) is the node."""
    return LabelSelector("contact", num_nodes=len(NEIGHBOURS))


def make_qp_agent(env):
    """The QP internal agent with the env's speed limit and substeps."""
    from .qp import CartStemContactQPAgent

    return CartStemContactQPAgent.for_env(env)


def goal_classes(observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """Where the goal lies, from the observation at reset: behind the left obstacle (left of its inner corner,
    reachable only by pushing on the right one), behind the right one, or in the free band between them."""
    x_left, x_right, x_goal = observation[:, 2], observation[:, 3], observation[:, 7]
    classes = {"behind_left": x_goal < x_left + OBSTACLE_HALF_DIAGONAL,
               "behind_right": x_goal > x_right - OBSTACLE_HALF_DIAGONAL}
    classes["free"] = ~(classes["behind_left"] | classes["behind_right"])
    return classes


def episode_metrics(episodes: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """The task's evaluation quantities (``eval/<name>``), from the rollout trace: where the failures come from.

    The configuration of each step is the env's ``config_rule`` label (the paper's geometric rule: the graph's node
    under the rule Selector, and defined for the SAC baselines too, which have no graph nodes), recorded through the
    task's ``trace_keys``.
    ``final_error/<class>``: mean final |x_tip - x_goal| [cm] per goal class (success: < 0.15);
    ``contact_share/<class>``: mean share of an episode's actions taken in a contact configuration;
    ``options_per_episode/<class>``: options started per episode (the Evaluator's moves to a neighbour);
    ``free_goals/failed_without_contact``: share of the free-goal episodes that end unsolved with every action taken
    in the free configuration (every start is free: for the graph, the free node's internal agent fell short on its
    own), with ``free_goals/error_failed_without_contact`` their mean final error [cm];
    ``free_goals/failed_after_contact``: share that end unsolved after an action in a contact configuration.
    Rates over an empty set are left out (TensorBoard takes finite numbers only).
    """
    start, final = episodes["observation"][:, 0], episodes["final_observation"]
    length = episodes["length"].long()
    configuration = episodes["config_rule"].reshape(length.shape[0], -1)
    valid = torch.arange(configuration.shape[1])[None] < length[:, None]
    contact = (configuration != FREE_NODE) & valid
    contact_share = contact.sum(-1) / length.clamp(min=1)
    in_option = episodes["in_option"].reshape(configuration.shape).bool() & valid
    options = (in_option & ~torch.nn.functional.pad(in_option[:, :-1], (1, 0))).sum(-1)
    error = (final[:, 1] - final[:, 7]).abs()
    solved, touched = episodes["success"].bool(), contact.any(-1)
    classes = goal_classes(start)
    out = {}
    for name, mask in classes.items():
        if bool(mask.any()):
            out[f"final_error/{name}"] = float(error[mask].mean())
            out[f"contact_share/{name}"] = float(contact_share[mask].float().mean())
            out[f"options_per_episode/{name}"] = float(options[mask].float().mean())
    free = classes["free"]
    if bool(free.any()):
        alone = free & ~solved & ~touched
        out["free_goals/failed_without_contact"] = float(alone.sum() / free.sum())
        out["free_goals/failed_after_contact"] = float((free & ~solved & touched).sum() / free.sum())
        if bool(alone.any()):
            out["free_goals/error_failed_without_contact"] = float(error[alone].mean())
    return out


METRIC_NAMES = (*(f"final_error/{name}" for name in GOAL_CLASS_NAMES),
                *(f"contact_share/{name}" for name in GOAL_CLASS_NAMES),
                *(f"options_per_episode/{name}" for name in GOAL_CLASS_NAMES), "free_goals/failed_without_contact",
                "free_goals/error_failed_without_contact", "free_goals/failed_after_contact")
"""The names :func:`episode_metrics` returns (TensorBoard's first screen charts them)."""


class ContactForGoal(EvaluatorRule):
    """A rule in the Evaluator's place: the node a goal needs is the contact opposite it (a goal behind the left
    obstacle is reached by pushing on the right one, and the other way round), the free node for a free goal; stay
    there, else move to it, or to the free node where it is not a neighbour."""

    def choose(self, node: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        classes = goal_classes(observation)
        target = torch.where(classes["behind_left"], NODE_NAMES.index("right"), FREE_NODE)
        target = torch.where(classes["behind_right"], NODE_NAMES.index("left"), target)
        slots, real = self.neighbour_index[node], self.neighbour_mask[node]
        reaches = (slots == target[:, None]) & real
        via_free = ((slots == FREE_NODE) & real).float().argmax(-1)
        return torch.where(reaches.any(-1), reaches.float().argmax(-1), via_free)


def make_evaluator_rule(env) -> ContactForGoal:
    """The hand-set Evaluator rule, for the warm-up's Evaluator demonstrations (``--collector.warmup rule``)."""
    graph = ConfigurationGraph(NEIGHBOURS, identifier_dim=1)
    return ContactForGoal(graph.neighbour_index, graph.neighbour_mask).to(env.device)


def episode_positions(observation: torch.Tensor) -> dict[str, torch.Tensor]:
    """Cart, tip and goal x along an episode [cm]."""
    return {"x_cart": observation[:, 0], "x_tip": observation[:, 1], "x_goal": observation[:, 7]}


def make_task() -> GraphTask:
    """The CartStemContact graph task."""
    return GraphTask(
        name="cart_stem_contact",
        make_env=make_env,
        neighbours=NEIGHBOURS,
        node_names=NODE_NAMES,
        selectors={"rule": rule_selector, "contact": contact_selector},
        label_keys={"accuracy": "contact", "accuracy_rule": "config_rule"},
        selector_label_key="config_rule",
        exploration=HeldSignExploration(hold_steps=REFERENCE_HOLD_STEPS),
        internal_agents={"qp": AgentOffer(make=make_qp_agent, env_features=("linearisation",),
                                          description="ProxSuite QP on the simulator's tip sensitivity")},
        evaluator_rule=AgentOffer(make=make_evaluator_rule, description="the contact opposite the goal, the "
                                  "free node for a free goal"),
        goal_classes=goal_classes,
        showcase_classes=("behind_left", "behind_right"),
        episode_metrics=episode_metrics,
        metric_names=METRIC_NAMES,
        trace_keys=("config_rule",),
        episode_positions=episode_positions,
        positions_label="x [cm]",
        env_options=CartStemContactOptions,
        defaults=RecipeDefaults(selector="rule", internal="qp", external="sac", total_frames=60_000,
                                sac_total_frames=250_000,
                                transfer_swaps={"qp_node_1": (1,), "qp_nodes_0_2": (0, 2), "qp_all_nodes": (0, 1, 2)}),
        methods=STUDY_METHODS,
        gym_id="cgraph/CartStemContact-v0",
        docs="docs/envs/cart_stem_contact.md",
    )
