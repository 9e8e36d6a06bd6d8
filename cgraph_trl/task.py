"""GraphTask: what the kit needs to know about an environment to train a configuration-graph controller on it.

The kit names no environment. An environment package describes itself once, with one :class:`GraphTask` (see
``docs/architecture.md``, "How to add an environment"): how to make its batched TorchRL environments, its graph
(neighbour lists and node names), its rule / collision Selectors and the env entries that hold a node label, the
exploration policy that collects labelled states for the learned Selector, the non-learned internal and external
agents it offers (a QP adapter, an expert table), and the goal classes for per-class success. Recipes take
``--task <name>`` and read every size (observation and action widths, episode length) from the environment's specs.

Example:
    >>> import cgraph_envs
    >>> task = cgraph_envs.make_task(name)  # a registered environment  # doctest: +SKIP
    >>> env = task.make_env(8, device="cpu", seed=0)  # doctest: +SKIP
    >>> env_sizes(env)  # doctest: +SKIP
    EnvSizes(obs_dim=8, action_dim=1, max_episode_steps=30)
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

__all__ = [
    "AgentOffer",
    "EnvFactory",
    "EnvSizes",
    "ExplorationPolicy",
    "GraphTask",
    "HeldSignExploration",
    "Method",
    "RecipeDefaults",
    "UniformExploration",
    "check_agent_choice",
    "check_selector_choice",
    "env_sizes",
    "labelled_keys",
    "parse_env_options",
]


class EnvFactory(Protocol):
    """Builds a task's batched TorchRL environment.

    Called as ``make_env(num_envs, device=..., seed=..., features=..., blocks=..., **options)``: ``features`` are
    optional env behaviours: outputs that the chosen agents read (:attr:`AgentOffer.env_features`, e.g.
    ``"linearisation"``) and ``"reset_nonfinite"`` (a diverged environment is reset and flagged inside the step
    instead of raising, for long data-collection runs); ``blocks`` splits the batch into that many equal blocks that
    draw the same episodes, block 0 those of an env of ``num_envs / blocks`` with the same seed (a stack's runs evaluate
    on one set of fixed episodes); ``options`` are the fields of the task's :attr:`GraphTask.env_options` dataclass.
    An env raises ValueError for a feature it does not offer or a ``blocks`` that does not divide ``num_envs``.
    """

    def __call__(self, num_envs: int, *, device: str | torch.device = "cpu", seed: int | None = None,
                 features: frozenset[str] = frozenset(), blocks: int = 1, **options: Any) -> EnvBase: ...


class ExplorationPolicy(Protocol):
    """The policy that explores the state space for the learned Selector's labelled states.

    ``__call__(episode_step, held, generator)`` gets each environment's step within its episode (int64 [N]), the
    policy's own per-environment memory (``held``, shaped like an action batch, zeros at the start; the policy returns
    its new value), and the generator to draw from; it returns ``(action [N, *action_shape], held)``.
    """

    def __call__(self, episode_step: torch.Tensor, held: torch.Tensor,
                 generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclasses.dataclass(frozen=True)
class UniformExploration:
    """Uniform actions in [-1, 1] at every step."""

    def __call__(self, episode_step: torch.Tensor, held: torch.Tensor,
                 generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.rand(held.shape, generator=generator, device=held.device) * 2 - 1, held


@dataclasses.dataclass(frozen=True)
class HeldSignExploration:
    """A random +-1 action (a sign per entry) drawn at episode step 0 and held for the first ``hold_steps`` actions,
    then uniform actions: it drives the actuators to their bounds, and so into the contacts, early in each episode.

    Attributes:
        hold_steps: Actions of the held phase (the draw at step 0 included).
    """

    hold_steps: int

    def __post_init__(self) -> None:
        if isinstance(self.hold_steps, bool) or not isinstance(self.hold_steps, int) or self.hold_steps < 0:
            raise ValueError(f"HeldSignExploration.hold_steps must be a non-negative integer, got {self.hold_steps!r}")

    def __call__(self, episode_step: torch.Tensor, held: torch.Tensor,
                 generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        uniform = torch.rand(held.shape, generator=generator, device=held.device) * 2 - 1
        sign = torch.where(torch.rand(held.shape, generator=generator, device=held.device) < 0.5, -1.0, 1.0)
        per_env = (held.shape[0],) + (1,) * (held.dim() - 1)
        held = torch.where((episode_step == 0).view(per_env), sign, held)
        return torch.where((episode_step < self.hold_steps).view(per_env), held, uniform), held


@dataclasses.dataclass(frozen=True)
class AgentOffer:
    """A non-learned agent an environment offers for the graph's nodes (a QP adapter, an expert trajectory table).

    Attributes:
        make: Builds the agent from the environment it will act in (it reads the env's parameters, e.g. the
            actuator's speed limit, rather than copies of them): ``make(env) -> TensorDictModuleBase`` writing
            ``"action"``. An external agent serves every node from ``("option", "start_node")`` and
            ``("option", "goal")``; a fixed-length one exposes ``option_length`` [actions].
        env_features: Optional env outputs the agent reads, requested from :attr:`GraphTask.make_env` (e.g.
            ``("linearisation",)`` for a QP agent that reads the simulator's sensitivity).
        description: One line for ``--help`` and the docs.
    """

    make: Callable[[EnvBase], TensorDictModuleBase]
    env_features: tuple[str, ...] = ()
    description: str = ""


@dataclasses.dataclass(frozen=True)
class RecipeDefaults:
    """What the recipes run on a task when a setting is left unset (``None`` on the command line).

    Attributes:
        selector: The graph recipe's Selector (``--selector``); None: the task's first Selector.
        internal: The graph recipe's internal agent (``--internal``): "sac" or an offered internal agent.
        external: The graph recipe's external agent (``--external``): "sac" or an offered external agent.
        total_frames: Training env steps of a graph run (``train_graph.py``; ``compare.py``'s cap of the graph
            methods).
        sac_total_frames: Training env steps of a SAC baseline run (``train_sac.py``; ``compare.py``'s cap of the
            SAC methods).
        transfer_swaps: The graph recipe's transfer experiment after a run with SAC internal agents: for each swap
            (its name), the nodes whose internal agent the offered one replaces; None: each offered internal agent in
            every node (``<offer>_all_nodes``), and ``compare.py`` labels no swap.

    Raises:
        TypeError: A field of the wrong type (an unknown field is Python's own TypeError, which names it).
        ValueError: A run length below 1 or a swap with a negative node; :class:`GraphTask` also checks the agent
            and Selector names and the swaps' nodes against what the task offers.
    """

    selector: str | None = None
    internal: str = "sac"
    external: str = "sac"
    total_frames: int = 100_000
    sac_total_frames: int = 250_000
    transfer_swaps: Mapping[str, tuple[int, ...]] | None = None

    def __post_init__(self) -> None:
        for name in ("selector", "internal", "external"):
            value = getattr(self, name)
            if not (isinstance(value, str) and value) and not (name == "selector" and value is None):
                raise TypeError(f"RecipeDefaults.{name} must be a non-empty string"
                                f"{' or None' if name == 'selector' else ''}, got {value!r}")
        for name in ("total_frames", "sac_total_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"RecipeDefaults.{name} must be an int, got {value!r}")
            if value < 1:
                raise ValueError(f"RecipeDefaults.{name} must be >= 1, got {value}")
        if self.transfer_swaps is None:
            return
        if not isinstance(self.transfer_swaps, Mapping):
            raise TypeError(f"RecipeDefaults.transfer_swaps must be a mapping of swap name to a tuple of nodes or "
                            f"None, got {self.transfer_swaps!r}")
        for key, nodes in self.transfer_swaps.items():
            if not isinstance(key, str) or not isinstance(nodes, tuple) or \
                    any(isinstance(node, bool) or not isinstance(node, int) for node in nodes):
                raise TypeError(f"RecipeDefaults.transfer_swaps maps a swap name to a tuple of node indices, got "
                                f"{key!r}: {nodes!r}")
            if any(node < 0 for node in nodes):
                raise ValueError(f"RecipeDefaults.transfer_swaps[{key!r}] has a negative node: {nodes}")


@dataclasses.dataclass(frozen=True)
class Method:
    """A comparison method (a row of ``recipes/compare.py``): a recipe of the repository and the flags that make it.
    The kit's rows are ``cgraph_trl.experiments.methods.METHOD_TABLE``; a task adds its studies' rows
    (:attr:`GraphTask.methods`)."""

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
    """the page of docs/studies/ whose question the row answers (None: a row of the kit)"""

    @property
    def recipe(self) -> str:
        return Path(self.script).stem


@dataclasses.dataclass(frozen=True)
class GraphTask:
    """One environment, described to the kit (see the module docstring).

    Attributes:
        name: Registry name (``--task``), e.g. the environment package's folder name.
        make_env: The batched TorchRL environment factory (:class:`EnvFactory`).
        neighbours: The graph: for each node, the nodes the Evaluator may move to (the node itself optional).
        node_names: One short name per node (logs, figures).
        selectors: The non-learned Selectors, by name (``--selector``): ``make(env) -> TensorDictModuleBase`` writing
            ``"node"`` and ``"node_probs"`` (a rule on the observation with the env's own parameters, the simulated
            contact label). The first is the default.
        label_keys: Env entries that hold a node label, by TensorBoard tag: the trainer logs, for each,
            ``selector/<tag>`` = how often the running Selector agrees with it.
        selector_label_key: The env entry the learned Selector is trained to predict.
        exploration: The policy that collects the learned Selector's labelled states.
        internal_agents: Non-learned internal agents, by name (``--internal``; "sac" is the kit's own and always
            available).
        external_agents: Non-learned external agents, by name (``--external``; "sac" is the kit's own).
        demonstrator: A scripted policy of the whole task (``make(env)`` writing ``"action"`` from the env's
            outputs, e.g. a hand-written grasp and turn) whose transitions fill the buffers during the warm-up
            (``--collector.warmup demonstrator``); None: the task offers none.
        evaluator_rule: A hand-set rule in the Evaluators' place (``make(env)`` writing the Evaluator's keys
            ``("evaluator", "probs" | "slot" | "goal" | "log_prob")`` from ``"node"`` and the observation), whose
            choices the warm-up plays in a share of the environments (``--collector.warmup rule``: Evaluator
            demonstrations); None: the task offers none.
        goal_classes: Splits evaluation episodes by their goal: ``observation at reset [E, obs_dim] -> {class: bool
            mask [E]}`` (success is reported per class).
        showcase_classes: Goal classes whose solved episodes are worth recording (the hard ones); the recipes
            record the first solved episode of these classes, else the first episode.
        episode_metrics: Task quantities of an evaluation, logged as ``eval/<name>`` after each one:
            ``episodes -> {name: float}`` from the rollout trace (``observation`` [E, T, obs_dim],
            ``final_observation`` [E, obs_dim], ``success``, ``length``), e.g. the final error by goal class.
        metric_names: The names ``episode_metrics`` returns (TensorBoard's first screen charts them).
        trace_keys: Env entries the evaluation trace records for ``episode_metrics`` beside the controller's
            (e.g. the simulated contact label: the SAC baselines have no graph nodes to read it from).
        episode_positions: For the node-timeline view: ``observations [T, obs_dim] -> {label: values [T]}``.
        positions_label: The y-axis label of those positions (with its unit).
        env_options: A dataclass of the task-specific environment options (passed to ``make_env`` as keywords),
            or None; recipes take them as ``--env.options key=value``.
        observation_scale: Fixed multipliers of the first observation entries at the learned networks' input
            (None: raw), for entries whose units dwarf the rest (docs/method.md#decision-7-observation-scale); the
            observation itself, which metrics and Selectors read, is unchanged.
        defaults: What the recipes run on this task when a setting is left unset (:class:`RecipeDefaults`);
            its agent and Selector names must be ones the task offers, its swaps' nodes nodes of the graph.
        methods: The task's study rows of ``recipes/compare.py`` beside the kit's (:class:`Method`), each with its
            ``study`` page; their names must differ from the kit's.
        gym_id: The Gymnasium id of the single-environment face (for off-the-shelf agents such as
            Stable-Baselines3), or None.
        docs: The task's documentation page, relative to the repository (``docs/envs/<name>.md``).
    """

    name: str
    make_env: EnvFactory
    neighbours: tuple[tuple[int, ...], ...]
    node_names: tuple[str, ...]
    selectors: Mapping[str, Callable[[EnvBase], TensorDictModuleBase]]
    label_keys: Mapping[str, str]
    selector_label_key: str
    exploration: ExplorationPolicy
    internal_agents: Mapping[str, AgentOffer] = dataclasses.field(default_factory=dict)
    external_agents: Mapping[str, AgentOffer] = dataclasses.field(default_factory=dict)
    demonstrator: AgentOffer | None = None
    evaluator_rule: AgentOffer | None = None
    goal_classes: Callable[[torch.Tensor], Mapping[str, torch.Tensor]] | None = None
    showcase_classes: tuple[str, ...] = ()
    episode_metrics: Callable[[Mapping[str, torch.Tensor]], Mapping[str, float]] | None = None
    metric_names: tuple[str, ...] = ()
    trace_keys: tuple[str, ...] = ()
    episode_positions: Callable[[torch.Tensor], Mapping[str, torch.Tensor]] | None = None
    positions_label: str = "position"
    env_options: type | None = None
    observation_scale: tuple[float, ...] | None = None
    defaults: RecipeDefaults = dataclasses.field(default_factory=RecipeDefaults)
    methods: tuple[Method, ...] = ()
    gym_id: str | None = None
    docs: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"GraphTask.name must be a non-empty string, got {self.name!r}")
        if len(self.node_names) != len(self.neighbours):
            raise ValueError(f"task {self.name!r}: {len(self.node_names)} node names for {len(self.neighbours)} nodes")
        if not self.selectors:
            raise ValueError(f"task {self.name!r} offers no Selector: give at least one rule or collision Selector")
        reserved = {"sac"} & (set(self.internal_agents) | set(self.external_agents))
        if reserved:
            raise ValueError(f"task {self.name!r}: agent name(s) {sorted(reserved)} are the kit's own")
        if self.env_options is not None and not dataclasses.is_dataclass(self.env_options):
            raise TypeError(f"task {self.name!r}: env_options must be a dataclass type, got {self.env_options!r}")
        if self.showcase_classes and self.goal_classes is None:
            raise ValueError(f"task {self.name!r}: showcase_classes need goal_classes")
        if not isinstance(self.defaults, RecipeDefaults):
            raise TypeError(f"task {self.name!r}: defaults must be a RecipeDefaults, got {self.defaults!r}")
        if self.defaults.selector is not None:
            check_selector_choice(self, self.defaults.selector)
        check_agent_choice(self, "internal", self.defaults.internal)
        check_agent_choice(self, "external", self.defaults.external)
        for key, nodes in (self.defaults.transfer_swaps or {}).items():
            if any(node >= self.num_nodes for node in nodes):
                raise ValueError(f"task {self.name!r}: transfer swap {key!r} names nodes {nodes} of a "
                                 f"{self.num_nodes}-node graph")
        if not isinstance(self.methods, tuple) or not all(isinstance(method, Method) for method in self.methods):
            raise TypeError(f"task {self.name!r}: methods must be a tuple of Method, got {self.methods!r}")
        names = [method.name for method in self.methods]
        if len(set(names)) != len(names) or any(not method.study for method in self.methods):
            raise ValueError(f"task {self.name!r}: each of its methods needs a name of its own and a study page, got "
                             f"{[(method.name, method.study) for method in self.methods]}")

    @property
    def num_nodes(self) -> int:
        """Nodes of the task's graph."""
        return len(self.neighbours)

    def env_features(self, *agent_names: str) -> frozenset[str]:
        """The env features the named internal / external agents read (unknown and "sac" names read none)."""
        offers = [self.internal_agents.get(name) or self.external_agents.get(name) for name in agent_names]
        return frozenset(feature for offer in offers if offer is not None for feature in offer.env_features)

    def goal_class_names(self, env: EnvBase) -> tuple[str, ...]:
        """The goal classes' names, read off one reset of ``env`` (empty without goal classes)."""
        if self.goal_classes is None:
            return ()
        return tuple(self.goal_classes(env.reset()["observation"]))

    def success_by_class(self, episodes: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """Success rate of an evaluation trace (``evaluate_controller``'s) per goal class (NaN for an empty class)."""
        return self.mean_by_class(episodes, "success")

    def mean_by_class(self, episodes: Mapping[str, torch.Tensor], key: str) -> dict[str, float]:
        """Mean of a per-episode entry of an evaluation trace (``"success"``, ``"episode_return"``) per goal class
        (NaN for an empty class; {} without goal classes)."""
        if self.goal_classes is None or not episodes:
            return {}
        values = episodes[key].float()
        classes = self.goal_classes(episodes["observation"][:, 0])
        return {name: round(float(values[mask].mean()), 3) if bool(mask.any()) else float("nan")
                for name, mask in classes.items()}

    def showcase_episode(self, episodes: Mapping[str, torch.Tensor]) -> int:
        """Index of the episode to record: the first solved one of :attr:`showcase_classes`, else episode 0."""
        if self.goal_classes is None or not self.showcase_classes:
            return 0
        classes = self.goal_classes(episodes["observation"][:, 0])
        hard = torch.zeros_like(episodes["success"], dtype=torch.bool)
        for name in self.showcase_classes:
            hard |= classes[name]
        candidates = torch.nonzero(hard & episodes["success"]).flatten()
        return int(candidates[0]) if len(candidates) else 0


class EnvSizes(NamedTuple):
    """Sizes the kit reads from an environment's specs rather than from constants."""

    obs_dim: int
    action_dim: int
    max_episode_steps: int


def env_sizes(env: EnvBase) -> EnvSizes:
    """Observation width, action width and episode length [actions] of a batched env.

    Raises:
        ValueError: The env has no flat ``"observation"`` entry, its action is not a flat vector per environment,
            or it does not say how long its episodes last (a ``max_episode_steps`` attribute).
    """
    observation = env.observation_spec.get("observation", None)
    if observation is None or len(observation.shape) != len(env.batch_size) + 1:
        raise ValueError(f"{type(env).__name__} needs a flat 'observation' entry of shape [*batch, obs_dim]; its "
                         f"observation spec has {list(env.observation_spec.keys())}")
    action = env.action_spec
    if len(action.shape) != len(env.batch_size) + 1:
        raise ValueError(f"{type(env).__name__}'s action must be a vector per environment, got shape "
                         f"{list(action.shape)} for batch size {list(env.batch_size)}")
    steps = getattr(env, "max_episode_steps", None)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"{type(env).__name__} must say how long its episodes last (an int max_episode_steps "
                         f"attribute), got {steps!r}")
    return EnvSizes(int(observation.shape[-1]), int(action.shape[-1]), steps)


def parse_env_options(task: GraphTask, options: Sequence[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    """The task's env options from ``key=value`` strings (the recipes' ``--env.options``) or a mapping, typed and
    checked.

    Raises:
        ValueError: A string without '=', an option the task does not have, or a value of the wrong type / outside a
            Literal's choices; the message names the option and what it accepts.
    """
    if options is None or isinstance(options, Mapping):
        options = dict(options or {})
    else:
        malformed = [item for item in options if "=" not in item]
        if malformed:
            raise ValueError(f"env options are key=value strings, got {malformed}")
        options = dict(item.split("=", 1) for item in options)
    if task.env_options is None:
        if options:
            raise ValueError(f"task {task.name!r} takes no env options, got {sorted(options)}")
        return {}
    fields = {field.name: field for field in dataclasses.fields(task.env_options)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"task {task.name!r} has no env option(s) {unknown}; it has {sorted(fields)}")
    hints = typing.get_type_hints(task.env_options)
    parsed = {name: _parse_value(task.name, name, value, hints[name]) for name, value in options.items()}
    return dataclasses.asdict(task.env_options(**parsed))


def _parse_value(task: str, name: str, value: Any, hint: Any) -> Any:
    """One option value from its string form, by the field's type (Literal, bool, int, float, str, or one of them
    or None: "none" gives None)."""
    if not isinstance(value, str):
        return value
    arguments = typing.get_args(hint)
    if type(None) in arguments and len(arguments) == 2:
        if value.lower() == "none":
            return None
        hint = next(argument for argument in arguments if argument is not type(None))
    if typing.get_origin(hint) is typing.Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise ValueError(f"task {task!r}: env option {name!r} must be one of {list(choices)}, got {value!r}")
        return value
    try:
        if hint is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(value)
            return value.lower() in ("true", "1")
        if hint in (int, float):
            return hint(value)
    except ValueError:
        raise ValueError(f"task {task!r}: env option {name!r} must be a {hint.__name__}, got {value!r}") from None
    return value


def check_agent_choice(task: GraphTask, role: str, name: str) -> None:
    """Raises ValueError naming the choices when ``name`` is neither "sac" nor an agent the task offers."""
    offers: Mapping[str, AgentOffer] = task.internal_agents if role == "internal" else task.external_agents
    if name != "sac" and name not in offers:
        raise ValueError(f"task {task.name!r} offers no {role} agent {name!r}; choose from {['sac', *offers]}")


def check_selector_choice(task: GraphTask, name: str) -> None:
    """Raises ValueError naming the choices when ``name`` is neither "learned" nor a Selector the task offers."""
    if name != "learned" and name not in task.selectors:
        raise ValueError(f"task {task.name!r} offers no Selector {name!r}; choose from {[*task.selectors, 'learned']}")


def labelled_keys(task: GraphTask) -> Sequence[str]:
    """The env entries a trainer should keep from each step for the Selector-accuracy scalars."""
    return tuple(task.label_keys.values())

