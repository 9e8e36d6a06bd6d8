"""Config groups shared by the training recipes, defined once, and the recipes' command-line entry point.

Each group is a dataclass with a one-line docstring per field (tyro turns them into ``--help``); a recipe nests them
in its own ``Config`` and changes a default with ``dataclasses.field(default_factory=lambda: Group(x=...))``. A
field left at ``None`` takes the task's or the recipe's default, and the resolved value is what ``config.json``
records, so that a resumed run is the same experiment.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, TypeVar

from cgraph_trl.agents import EvaluatorSettings, SACSettings
from cgraph_trl.errors import CheckpointError, ConfigError, MissingExtraError, TrainingStopped
from cgraph_trl.trainer import TrainerConfig

__all__ = [
    "BufferConfig",
    "CollectorConfig",
    "ConfigError",
    "EnvConfig",
    "EvaluatorConfig",
    "GraphNetworkConfig",
    "GraphOptimConfig",
    "LoggerConfig",
    "NetworkConfig",
    "OptimConfig",
    "RECIPE_DEFAULTS",
    "ResumableConfig",
    "RunnerConfig",
    "TrainingRunConfig",
    "evaluator_settings",
    "fill_defaults",
    "make_schedule",
    "run_cli",
    "run_subcommand_cli",
    "sac_settings",
]


@dataclasses.dataclass
class EnvConfig:
    num_envs: int = 8
    """training environments simulated together (N)"""
    eval_episodes: int = 100
    """fixed evaluation episodes, run as one batch"""
    device: str = "cpu"
    """torch/Warp device of the simulators and networks"""
    options: tuple[str, ...] = ()
    """task-specific environment options as key=value (e.g. reset_mode=sofagym2022; each task's page in docs/envs/
    lists its options)"""


@dataclasses.dataclass
class CollectorConfig:
    total_frames: int | None = None
    """training env steps of the whole run (cap; None: the task's default for the recipe)"""
    steps_per_batch: int = TrainerConfig.steps_per_batch
    """collector steps per environment per batch [actions]"""
    warmup_frames: int = TrainerConfig.warmup_frames
    """env steps of uniform actions (and random Evaluator) at the start"""
    warmup: Literal["uniform", "demonstrator", "agents", "rule"] = "uniform"
    """the warm-up's actions: uniform, the task's scripted demonstrator (its transitions fill the buffers), the
    agents' own with only the Evaluator random (its transitions are stored: exploration for non-learned agents), or
    the agents' own with the task's Evaluator rule choosing in a share of the environments (Evaluator
    demonstrations, stored; the others choose at random)"""
    eval_interval: int = TrainerConfig.eval_interval
    """env steps between evaluations"""
    stop_after_solved: int | None = 8
    """stop this many evaluations after solving (rolling success >= 0.9); None runs to total_frames"""


@dataclasses.dataclass
class LoggerConfig:
    root: str | None = None
    """folder that holds runs/<recipe>/<timestamp>/ (None: the repository's runs/)"""
    checkpoint_interval: int = 6000
    """env steps between checkpoints (one is always written at the end)"""
    progress: bool = True
    """show a progress bar"""


@dataclasses.dataclass
class BufferConfig:
    capacity: int = 1_000_000
    """transitions kept per node and agent kind"""
    batch_size: int | None = None
    """transitions per node per gradient step (None: the recipe's default, 128; the SAC recipe's preset)"""


@dataclasses.dataclass
class OptimConfig:
    lr: float | None = None
    """Adam learning rate of actors, critics and temperatures (None: the recipe's default, 1e-4; the SAC recipe's
    preset)"""
    gamma: float = SACSettings.gamma
    """discount"""
    tau: float = SACSettings.tau
    """Polyak coefficient of the target critics"""
    updates_per_frame: float | None = None
    """gradient steps per env step per agent, the update ratio (None: the recipe's default, 1/6 = the authors' code's 5
    per 30-step episode; the SAC recipe's preset)"""
    learning_starts: int | None = None
    """no gradient step before this many env steps (None: the recipe's default, 0; the SAC recipe's preset)"""
    cloning_steps: int = 0
    """behaviour-cloning steps of the internal actors on their buffers when the warm-up ends (with
    --collector.warmup demonstrator: an imitation of the demonstrator before SAC takes over; 0: none)"""


@dataclasses.dataclass
class NetworkConfig:
    num_cells: int | None = None
    """hidden width of the SAC actors, critics and Evaluators (None: the recipe's default, 128, which keeps a CPU
    run to minutes; the SAC recipe's preset; paper: 512)"""
    depth: int | None = None
    """hidden layers of the SAC actors, critics and Evaluators (None: the recipe's default, 2; the SAC recipe's
    preset; paper: 3)"""
    scale_observation: bool = True
    """multiply the observation by the task's fixed observation_scale at the SAC networks' and Evaluators' input
    (docs/method.md#decision-7-observation-scale);
    false: raw inputs, as the authors' code"""
    critic_layer_norm: bool = False
    """layer normalisation in every SAC and Evaluator critic's hidden layers (not the authors' code's), which bounds the
    values a critic can reach (docs/method.md#decision-14-critic-layer-normalisation)"""


@dataclasses.dataclass
class GraphNetworkConfig(NetworkConfig):
    """The network group of the graph recipe: the shared one, the node identifiers and the learned Selector."""

    identifier_dim: int = 64
    """dimension of the node identifiers h_i"""
    selector_num_cells: int = 256
    """hidden width of the learned Selector's encoder"""


@dataclasses.dataclass
class GraphOptimConfig(OptimConfig):
    """The optimiser group of the graph recipe: the shared one and the learned Selector's supervised training."""

    selector_lr: float = 1e-4
    """Adam learning rate of the learned Selector"""
    selector_epochs: int = 30
    """epochs of the learned Selector's supervised training (at most)"""


@dataclasses.dataclass
class EvaluatorConfig:
    """The graph recipe's Evaluators: their policy, their losses' options and the Evaluator rule's warm-up share
    (checked by :func:`evaluator_settings`)."""

    policy: Literal["reference", "categorical"] = EvaluatorSettings.policy
    """'reference' (the authors' code's Evaluator: p = softmax(tanh z), SAC, as the paper) or 'categorical' (the slot
    sampled from the softmax of the attention logits, discrete SAC; docs/method.md#decision-10-categorical-evaluator)"""
    alpha_lr: float = 3e-4
    """Adam learning rate of the Evaluators' temperatures (the authors' code: 3e-4)"""
    critic_lr: float | None = None
    """Adam learning rate of the Evaluators' critics (None: --optim.lr)"""
    entropy_fraction: float = EvaluatorSettings.entropy_fraction
    """with categorical Evaluators: node i's target entropy as a fraction of log |N_i|, the entropy of a uniform
    choice, in [0, 1)"""
    backup_entropy: bool = EvaluatorSettings.backup_entropy
    """with categorical Evaluators: keep the temperature term in the critics' target (soft values); off, the critics
    learn the policy's plain values and the entropy regularises only the actors"""
    target_twins: Literal["min", "mean"] = EvaluatorSettings.target_twins
    """with categorical Evaluators: the twin target critics' minimum (clipped double Q) or mean in the critics' target
    (docs/method.md#decision-11-twin-mean-target)"""
    critic_loss: Literal["mse", "huber"] = EvaluatorSettings.critic_loss
    """with categorical Evaluators: the critics' squared error or Huber loss
    (docs/method.md#decision-13-huber-critic-loss)"""
    huber_delta: float = EvaluatorSettings.huber_delta
    """with --evaluator.critic-loss huber: the Huber loss's delta"""
    warmup_rule_share: float = 0.5
    """with --collector.warmup rule: the share of the training environments whose Evaluator choices the task's rule
    makes in the warm-up, in [0, 1]"""
    learn: bool = True
    """--evaluator.no-learn: the Evaluators keep their initial networks, never updated and their transitions not
    stored, so they keep exploring while the other agents learn (the authors' code's effective behaviour in one of
    its experiments: docs/method.md#frozen-evaluators)"""


@dataclasses.dataclass
class ResumableConfig:
    """The fields of a training recipe's ``Config`` that :func:`~cgraph_trl.experiments.run_folder.open_run` reads:
    where a resumed run comes from and its new cap. Every training recipe's ``Config`` subclasses it."""

    resume: str | None = None
    """a run folder (or its checkpoint.pt) to resume; its config.json is used, the other flags are ignored"""
    extend_to: int | None = None
    """with --resume: raise the run's cap to this many training env steps (continues a run that reached its cap)"""


@dataclasses.dataclass
class TrainingRunConfig(ResumableConfig):
    """A kit training recipe's ``Config`` base: resuming, and the env, collector and logger groups the trainer reads.
    The recipe subclasses it and adds its own fields and groups."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)


@dataclasses.dataclass
class RunnerConfig:
    """Where and how many runs at once: the launch options of ``recipes/compare.py`` and ``recipes/sweep.py``
    (their ``run`` subcommands subclass it, so the flags stay top-level: ``--jobs``, ``--backend``...)."""

    backend: Literal["ray", "local"] = "ray"
    """ray: one Ray task per run; local: a pool of --jobs threads on this machine, no Ray"""
    address: str | None = None
    """Ray cluster to join ('auto', '<head>:6379', 'ray://<head>:10001'); None: start a local Ray instance of
    --jobs x --cpus-per-run CPUs and stop it at the end"""
    jobs: int = 2
    """runs at once on this machine (local backend, local Ray instance)"""
    cpus_per_run: float = 1.0
    """CPUs each run holds (Ray num_cpus; the recipe's OMP_NUM_THREADS)"""
    gpus_per_run: float = 0.0
    """GPUs each run holds (Ray num_gpus; fractional: several runs per card)"""
    max_retries: int = 3
    """attempts after the first of a run whose worker or recipe process died (each resumes from its checkpoint)"""
    nice: int = 0
    """niceness added to every recipe process (a shared machine)"""
    dry_run: bool = False
    """print the runs' command lines and folders, run nothing"""


RECIPE_DEFAULTS = {"network": {"num_cells": 128, "depth": 2},
                   "optim": {"lr": 1e-4, "updates_per_frame": TrainerConfig.updates_per_frame,
                             "learning_starts": TrainerConfig.learning_starts},
                   "buffer": {"batch_size": SACSettings.batch_size}}
"""The values a None field of the shared groups takes in the graph recipe (and the SAC recipe's ``same-settings``
preset; its other presets override them)."""


def fill_defaults(config: Any, defaults: Mapping[str, Mapping[str, Any]] = RECIPE_DEFAULTS) -> Any:
    """``config`` with every None field of its ``network``, ``optim`` and ``buffer`` groups set from ``defaults``
    (``{group: {field: value}}``); explicit values are kept."""
    groups = {}
    for group, values in defaults.items():
        current = getattr(config, group)
        groups[group] = dataclasses.replace(current, **{name: value for name, value in values.items()
                                                        if getattr(current, name) is None})
    return dataclasses.replace(config, **groups)


def sac_settings(network: NetworkConfig, optim: OptimConfig, buffer: BufferConfig, *,
                 observation_scale: Sequence[float] | None = None) -> SACSettings:
    """The stacked SAC agents' settings from the recipe's groups (their None fields resolved first); the task's
    ``observation_scale`` is kept where ``network.scale_observation`` asks for it."""
    unresolved = [name for name, value in (("buffer.batch_size", buffer.batch_size), ("optim.lr", optim.lr),
                                           ("network.num_cells", network.num_cells), ("network.depth", network.depth))
                  if value is None]
    if unresolved:
        raise ConfigError(f"{unresolved} are unresolved: the recipe must fill its defaults first (fill_defaults)")
    return SACSettings(num_cells=network.num_cells, depth=network.depth, actor_lr=optim.lr, critic_lr=optim.lr,
                       alpha_lr=optim.lr, gamma=optim.gamma, tau=optim.tau, capacity=buffer.capacity,
                       batch_size=buffer.batch_size, critic_layer_norm=network.critic_layer_norm,
                       observation_scale=tuple(observation_scale) if observation_scale is not None
                       and network.scale_observation else None)


def evaluator_settings(evaluator: EvaluatorConfig) -> EvaluatorSettings:
    """The Evaluator kind's settings from the graph recipe's ``evaluator`` group, its loss options checked here
    (the warm-up share is :func:`~cgraph_trl.experiments.training.make_warmup`'s to check).

    Raises:
        ConfigError: A loss option that needs ``--evaluator.policy categorical`` without it, a non-positive critic
            learning rate or Huber delta, or a fraction outside its range (the message names the flag).
    """
    if evaluator.policy != "categorical" and evaluator.target_twins != EvaluatorSettings.target_twins:
        raise ConfigError(f"--evaluator.target-twins {evaluator.target_twins} needs --evaluator.policy categorical "
                          "(the reference Evaluator keeps SAC's clipped double Q)")
    if evaluator.policy != "categorical" and evaluator.critic_loss != EvaluatorSettings.critic_loss:
        raise ConfigError(f"--evaluator.critic-loss {evaluator.critic_loss} needs --evaluator.policy categorical "
                          "(the reference Evaluator keeps SAC's squared error)")
    if not evaluator.huber_delta > 0:
        raise ConfigError(f"--evaluator.huber-delta must be > 0, got {evaluator.huber_delta}")
    if evaluator.critic_lr is not None and not evaluator.critic_lr > 0:
        raise ConfigError(f"--evaluator.critic-lr must be > 0, got {evaluator.critic_lr}")
    if not 0.0 <= evaluator.entropy_fraction < 1.0:
        raise ConfigError(f"--evaluator.entropy-fraction must lie in [0, 1) (a fraction of log |N_i|), got "
                          f"{evaluator.entropy_fraction}")
    return EvaluatorSettings(evaluator.policy, evaluator.entropy_fraction, evaluator.backup_entropy,
                             evaluator.target_twins, evaluator.critic_loss, evaluator.huber_delta)


def make_schedule(collector: CollectorConfig, logger: LoggerConfig, optim: OptimConfig) -> TrainerConfig:
    """The trainer's schedule from the recipe's resolved collector, logger and optimiser groups.

    Raises:
        ConfigError: A value the trainer rejects (the message names the field).
    """
    try:
        return TrainerConfig(total_frames=collector.total_frames, steps_per_batch=collector.steps_per_batch,
                             warmup_frames=collector.warmup_frames, learning_starts=optim.learning_starts,
                             updates_per_frame=optim.updates_per_frame, eval_interval=collector.eval_interval,
                             stop_after_solved=collector.stop_after_solved,
                             checkpoint_interval=logger.checkpoint_interval, cloning_steps=optim.cloning_steps)
    except (TypeError, ValueError) as error:
        raise ConfigError(str(error)) from None


ConfigT = TypeVar("ConfigT")


def run_cli(main: Callable[[ConfigT], Any], config_type: type[ConfigT], *, prog: str | None = None) -> None:
    """Parses the command line into ``config_type`` (tyro) and runs ``main``; a configuration or checkpoint error
    is printed as one line naming the problem, and the process exits with status 2 (no Python traceback)."""
    import tyro

    _run_reporting_errors(main, tyro.cli(config_type, prog=prog))


def run_subcommand_cli(commands: Mapping[str, tuple[type, Callable[[Any], int | None]]], *, prog: str) -> None:
    """Parses ``<prog> <subcommand> ...`` into the subcommand's config type (tyro) and runs its function, then exits
    with the status it returns (None: 0); errors as in :func:`run_cli`.

    Args:
        commands: ``{subcommand: (config type, function)}``, e.g. ``{"run": (Run, launch), "report": (Report,
            write_report)}``.
    """
    import tyro

    config = tyro.extras.subcommand_cli_from_dict({name: kind for name, (kind, _) in commands.items()}, prog=prog)
    main = next(function for kind, function in commands.values() if isinstance(config, kind))
    sys.exit(_run_reporting_errors(main, config) or 0)


def _run_reporting_errors(main: Callable[[Any], Any], config: Any) -> Any:
    """``main(config)``; a configuration or checkpoint error, or a missing optional extra, becomes one ``error: ...``
    line and exit status 2; a training stopped by a signal (its checkpoint written) one ``stopped: ...`` line, then
    the process dies by that signal (its default action: no interpreter teardown, which can hang on a GPU)."""
    try:
        return main(config)
    except (ConfigError, CheckpointError, MissingExtraError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    except TrainingStopped as stop:
        print(f"stopped: {stop}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        signal.signal(stop.signum, signal.SIG_DFL)
        os.kill(os.getpid(), stop.signum)
        sys.exit(128 + stop.signum)  # not reached where the signal's default action ends the process
