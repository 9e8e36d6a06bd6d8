"""GraphTrainer: collection, routing and update schedule of a graph controller, with its evaluations and checkpoints.

One training iteration (docs/method.md#control-loop, #schedule-and-hyperparameters, #evaluation-protocol):

1. a torchrl ``Collector`` runs the :class:`~cgraph_trl.modules.controller.HierarchicalController` on N training
   environments for T steps (a batch [N, T]); during the warm-up the controller acts uniformly with a random
   Evaluator and no Evaluator transition is stored;
2. the Selector labels every s_{t+1} (``("next", "node")``), and the :class:`~cgraph_trl.data.router.TransitionRouter`
   turns each step, in time order, into internal, Evaluator and external transitions, which extend each agent kind's
   per-node replay buffers;
3. update rounds, at an update-to-data ratio (default 1/6 gradient step per env step per agent, the authors' code's 5
   per agent per 30-step episode): each round is one stacked SAC step of every learned agent kind, in the order given
   (external, internal, Evaluator), with the buffers' ready masks;
4. every ``eval_interval`` training env steps, one batch of fixed evaluation episodes (:mod:`cgraph_trl.evaluation`);
5. periodic checkpoints (:mod:`cgraph_trl.checkpoint`) that hold everything a resumed run needs to continue the same
   curve: networks, optimisers, buffers, router and controller state, RNG states, the environments' simulator state
   and the collector's carrier.

The SAC baseline is this trainer with a one-node graph ``[[0]]`` and only an internal agent kind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType

from cgraph_trl.agents import AgentKind, agent_scalars, clone_behaviour
from cgraph_trl.checkpoint import (
    collector_carrier,
    host_copy,
    load_checkpoint,
    restore_carrier,
    restore_like,
    save_checkpoint,
)
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.errors import TrainingStopped
from cgraph_trl.evaluation import EvaluationRecord, rollout
from cgraph_trl.logging import TrainingLogger, controller_scalars
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.stopping import on_stop_signals
from cgraph_trl.views import episode_nodes_figure, evaluator_moves_figure

with warnings.catch_warnings():
    # torchrl 0.15 deprecates its own VanillaWeightUpdater when torchrl.collectors is first imported; the warning is
    # attributed to <frozen abc>, so a filter by module cannot catch it.
    warnings.filterwarnings("ignore", message="Creating .* which inherits from WeightUpdaterBase is deprecated",
                            category=DeprecationWarning)
    from torchrl.collectors import Collector

__all__ = ["CHECKPOINT_FORMAT", "GraphTrainer", "TrainerConfig", "seed_everything"]

CHECKPOINT_FORMAT = "cgraph_trl.graph_trainer/2"
"""The ``format`` entry of a :class:`GraphTrainer` checkpoint."""


@dataclasses.dataclass
class TrainerConfig:
    """Schedule of a graph-controller run (every count in training env steps unless noted).

    Attributes:
        total_frames: Training env steps of the whole run (the authors' code's N_EPOCH: 250k).
        steps_per_batch: Collector steps per environment per batch (T); a batch holds num_envs * T env steps.
        warmup_frames: Env steps of uniform actions and random Evaluator at the start (the authors' code: 500);
            Evaluator transitions are stored only after it, unless the agents act in it (the controller's
            ``warmup_agents``). Rounded up to whole batches.
        learning_starts: No gradient step before this many env steps (0: only the buffers' ready masks gate updates,
            as the authors' code; the SB3 baseline uses 500).
        updates_per_frame: Gradient steps per env step per agent (the authors' code: 5 per 30-step episode = 1/6;
            SB3: 5).
        eval_interval: Env steps between evaluations (the authors' code: 600).
        eval_seed: Seed of the evaluation env before every evaluation (the same episodes each time).
        solve_threshold: Rolling success rate that counts as solved (docs/method.md#decision-6-evaluation: 0.9).
        solve_window: Rolling window [evaluations] (docs/method.md#decision-6-evaluation: 8).
        stop_after_solved: Stop once solved and this many more evaluations have run (None: run to total_frames).
        checkpoint_interval: Env steps between checkpoints (0: only at the end).
        cloning_steps: Behaviour-cloning steps of the internal agents' actors on their buffers, once, when the
            warm-up ends (0: none). After a demonstrator's warm-up the buffers hold its transitions only, so the
            actors start SAC from an imitation of it (docs/method.md#decision-8-demonstration-warm-up).
    """

    total_frames: int = 250_000
    steps_per_batch: int = 30
    warmup_frames: int = 500
    learning_starts: int = 0
    updates_per_frame: float = 1.0 / 6.0
    eval_interval: int = 600
    eval_seed: int = 1_000_003
    solve_threshold: float = 0.9
    solve_window: int = 8
    stop_after_solved: int | None = None
    checkpoint_interval: int = 0
    cloning_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("total_frames", "steps_per_batch", "eval_interval", "solve_window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainerConfig.{name} must be a positive integer, got {value!r}")
        for name in ("warmup_frames", "learning_starts", "checkpoint_interval", "cloning_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"TrainerConfig.{name} must be a non-negative integer, got {value!r}")
        if not (math.isfinite(self.updates_per_frame) and self.updates_per_frame >= 0):
            raise ValueError(f"TrainerConfig.updates_per_frame must be finite and >= 0, got {self.updates_per_frame}")
        if self.stop_after_solved is not None and self.stop_after_solved < 0:
            raise ValueError(f"TrainerConfig.stop_after_solved must be None or >= 0, got {self.stop_after_solved}")


def seed_everything(seed: int) -> None:
    """Seeds python's, numpy's global and torch's global generators (the envs and buffers have their own)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the global stream, for any library that draws from it)
    torch.manual_seed(seed)


@contextlib.contextmanager
def _stop_requests() -> Iterator[list[int]]:
    """While the block runs, SIGINT and SIGTERM are recorded in the yielded list instead of interrupting (the loop
    stops where its state is whole: a signal in the middle of an update would leave a checkpoint half-stepped); a
    second signal raises KeyboardInterrupt at once (:func:`~cgraph_trl.stopping.on_stop_signals`: main thread only,
    the previous handlers back after the block)."""
    requested: list[int] = []

    def request(signum: int, frame: Any) -> None:
        if requested:
            raise KeyboardInterrupt
        requested.append(signum)

    with on_stop_signals(request):
        yield requested


class GraphTrainer:
    """Trains a :class:`HierarchicalController` on a batched env (see the module docstring for the loop).

    Args:
        env: The training env, batch size [N], with ``state_dict()`` / ``load_state_dict()`` (checkpoints) and
            ``max_episode_steps``; wrapped here with ``InitTracker`` and the controller's option primer.
        eval_env: The evaluation env, batch size [E] (E fixed episodes, default 100, run as one batch).
        controller: The hierarchical controller (Selector, Evaluator, agents); every batch logs the scalars its
            modules say they log (:class:`~cgraph_trl.agents.LoggedScalars`, e.g. ``qp/fallbacks``).
        router: The ``TransitionRouter`` of N environments.
        agents: The learned agent kinds, in update order (external, internal, Evaluator); a kind the router fills
            but that is not listed (e.g. internal with QP agents) is not stored.

    Keyword Args:
        config: The schedule.
        logger: Where scalars go (None: nothing is logged to disk, only :attr:`history`-less runs).
        checkpoint_path: File of the periodic and final checkpoints (None: no checkpoint).
        eval_positions: Optional ``observation [T, obs] -> {label: values [T]}`` for the episode view (the task's
            ``episode_positions``).
        positions_label: The y-axis label of those values, with its unit.
        label_keys: Env entries that hold a node label, by TensorBoard tag (the task's ``label_keys``): each batch
            logs ``selector/<tag>``, the fraction of steps where the running Selector agrees with it.
        goal_classes: ``observation at reset [E, obs_dim] -> {class: bool mask [E]}`` (the task's): each evaluation
            logs ``eval/success_by_goal/<class>`` (per stacked run, as ``episode_metrics``).
        episode_metrics: ``episodes -> {name: float}`` (the task's): each evaluation logs ``eval/<name>``
            (``eval/group_<g>/<name>`` per stacked run, its nodes made run-local).
        trace_keys: Env entries the evaluation trace also records for ``episode_metrics`` (the task's
            ``trace_keys``, e.g. a simulated contact label).
        stack: Independent runs stacked in this one (stacked runs, e.g. seeds; a recipe's ``--stack``): the training
            env holds ``stack`` contiguous blocks of N / stack environments and the evaluation env blocks of E / stack
            episodes, one block per run, and the graph is the runs' disjoint union (a Selector that keeps each block
            in its run's nodes, see :class:`~cgraph_trl.modules.selector.BlockSelector`), so one stacked update steps
            every run's agents.
            Every count of ``config`` (frames, intervals, updates per frame) is per run; evaluation scores and steps
            to solve are per run (logged as ``eval/group_<g>/...``), and the trainer stops once every run has.
        capture_updates: Replay each agent kind's update as a captured CUDA graph (:class:`CudaGraphUpdater`,
            captured at its first update); None: on a CUDA env.

    Example:
        >>> trainer = GraphTrainer(env, eval_env, controller, router, agents, config=TrainerConfig(total_frames=600),
        ...                        logger=TrainingLogger("runs/x"))  # doctest: +SKIP
        >>> summary = trainer.train()  # doctest: +SKIP
    """

    ROUND_CHUNK = 256
    """Update rounds whose batches a CUDA-graph updater draws at once (bounds the GPU memory of the draw)."""

    def __init__(
        self,
        env: EnvBase,
        eval_env: EnvBase,
        controller: HierarchicalController,
        router: TransitionRouter,
        agents: Sequence[AgentKind],
        *,
        config: TrainerConfig,
        logger: TrainingLogger | None = None,
        checkpoint_path: str | Path | None = None,
        eval_positions: Callable[[torch.Tensor], Mapping[str, torch.Tensor]] | None = None,
        positions_label: str = "position",
        label_keys: Mapping[str, str] | None = None,
        goal_classes: Callable[[torch.Tensor], Mapping[str, torch.Tensor]] | None = None,
        episode_metrics: Callable[[Mapping[str, torch.Tensor]], Mapping[str, float]] | None = None,
        trace_keys: Sequence[str] = (),
        stack: int = 1,
        capture_updates: bool | None = None,
    ) -> None:
        names = [kind.name for kind in agents]
        if len(set(names)) != len(names):
            raise ValueError(f"each agent kind may appear once, got {names}")
        if env.batch_size.numel() != router.num_envs or len(env.batch_size) != 1:
            raise ValueError(f"env batch size {list(env.batch_size)} does not match the router's {router.num_envs}")
        if isinstance(stack, bool) or not isinstance(stack, int) or stack < 1:
            raise ValueError(f"stack must be a positive integer, got {stack!r}")
        for what, size in (("training env", env.batch_size.numel()), ("evaluation env", eval_env.batch_size.numel())):
            if size % stack:
                raise ValueError(f"the {what} holds {size} environments, not a multiple of stack={stack}")
        device = torch.device(env.device)
        if capture_updates is None:
            capture_updates = device.type == "cuda"
        if capture_updates and device.type != "cuda":
            raise ValueError(f"capture_updates needs a CUDA env, got device {device}")
        self.base_env, self.base_eval_env = env, eval_env
        self.env = TransformedEnv(env, Compose(InitTracker(), controller.make_primer(env.device)))
        self.eval_env = TransformedEnv(eval_env, Compose(InitTracker(), controller.make_primer(eval_env.device)))
        self.controller = controller
        self.router = router
        self.agents = list(agents)
        self.config = config
        self.logger = logger
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path is not None else None
        self.eval_positions = eval_positions
        self.positions_label = positions_label
        self.label_keys = dict(label_keys or {})
        self.goal_classes = goal_classes
        self.episode_metrics = episode_metrics
        self.trace_keys = tuple(trace_keys)
        self.num_envs = int(env.batch_size[0])
        self.stack = stack
        self.capture_updates = capture_updates
        self._captured: dict[str, Any] = {}
        self.eval_steps = int(getattr(eval_env, "max_episode_steps", config.steps_per_batch))
        self.collector = Collector(self.env, controller, frames_per_batch=self.num_envs * config.steps_per_batch,
                                   total_frames=-1, exploration_type=ExplorationType.RANDOM)
        collector_carrier(self.collector)  # fail now, not at the first checkpoint
        controller.reset_counters()
        self._iterator = None
        self.frames = 0
        self.cloned = False
        self.update_credit = 0.0
        self.next_eval = config.eval_interval
        self.next_checkpoint = config.checkpoint_interval or None
        self.evaluations = EvaluationRecord(stack, window=config.solve_window, threshold=config.solve_threshold)
        self.episode_return = torch.zeros(self.num_envs, device=env.device)
        self.last_eval: dict[str, torch.Tensor] = {}
        self.evaluator_choices = torch.zeros(controller.num_nodes, controller.num_nodes, dtype=torch.long)

    # ------------------------------------------------------------------ logging
    def _log(self, values: Mapping[str, float | torch.Tensor], step: int | None = None) -> None:
        if self.logger is not None:
            self.logger.scalars(values, self.frames if step is None else step)

    # ------------------------------------------------------------------ one batch
    def _label_next(self, batch: TensorDictBase) -> TensorDictBase:
        """The steps the router reads, with the Selector's node of every s_{t+1} as ``("next", "node")``."""
        steps = batch.select("observation", "action", "node", "evaluator", "option", *self.label_keys.values(),
                             ("next", "observation"), ("next", "reward"), ("next", "terminated"), ("next", "done"),
                             strict=False)
        selector = self.controller.selector
        flat = batch.get("next").reshape(-1).select(*selector.in_keys).copy()
        with torch.no_grad():
            selector(flat)
        steps.set(("next", "node"), flat.get("node").reshape(batch.shape))
        return steps

    def _route(self, steps: TensorDictBase, *, store_evaluator: bool) -> dict[str, int]:
        """Feeds the router step by step in time order and extends every kind's buffers once."""
        n, horizon = steps.shape
        steps.set("store_evaluator", torch.full((n, horizon), store_evaluator, dtype=torch.bool,
                                                device=steps.get("node").device))
        routed: dict[str, list[TensorDictBase]] = {kind.name: [] for kind in self.agents}
        # Episode statistics stay on the env's device: sums, no per-step host copy.
        finished = torch.zeros((), device=self.episode_return.device)
        finished_return, finished_success = finished.clone(), finished.clone()
        for t in range(horizon):
            step = steps[:, t]
            out = self.router(step)
            for name in routed:
                routed[name].append(getattr(out, name))
            self.episode_return += step.get(("next", "reward")).reshape(n).to(self.episode_return)
            done = step.get(("next", "done")).reshape(n).to(self.episode_return.device)
            success = step.get(("next", "terminated")).reshape(n).to(self.episode_return.device)
            finished += done.sum()
            finished_return += torch.where(done, self.episode_return, 0.0).sum()
            finished_success += (done & success).sum()
            self.episode_return = torch.where(done, 0.0, self.episode_return)
        counts = {}
        for kind in self.agents:
            transitions = torch.cat(routed[kind.name], dim=0)
            kind.buffers.extend(transitions)
            counts[kind.name] = transitions.shape[0]
        if finished > 0:
            self._log({"train/episode_return": finished_return / finished,
                       "train/success_rate": finished_success / finished, "train/episodes": finished})
        return counts

    def _selector_scalars(self, steps: TensorDictBase) -> dict[str, torch.Tensor]:
        node, out = steps.get("node"), {}
        for tag, key in self.label_keys.items():
            if key in steps.keys():
                out[f"selector/{tag}"] = (node == steps.get(key)).float().mean()
        return out

    def _update(self, rounds: int) -> None:
        """``rounds`` update rounds: one stacked SAC step of each agent kind per round, in the configured order.

        A CUDA-graph updater gets the round's batches drawn at once per kind (``sample_rounds``, in chunks of
        :attr:`ROUND_CHUNK`): per-call sampling would cost more host time than the replayed update itself. The eager
        path samples per update (the CPU's recorded curves stay reproducible). The CUDA path checks readiness on the
        buffers' host-side lengths: no host sync between replays. Within a chunk it runs each kind's steps in turn
        rather than round by round: no kind's loss reads another kind's networks, so the updates are the same.
        """
        sums: dict[str, list[torch.Tensor]] = {}
        metric_names: dict[str, list[str]] = {}
        ready_masks: dict[str, torch.Tensor] = {}
        done = 0
        while done < rounds:
            chunk = min(rounds - done, self.ROUND_CHUNK) if self.capture_updates else 1
            for kind in self.agents:
                if self.capture_updates:
                    if not bool(kind.buffers.ready().any()):
                        continue
                    batches, ready = kind.buffers.sample_rounds(chunk)
                    batches = [batches[r] for r in range(chunk)]
                else:
                    if len(kind.buffers) == 0:
                        continue
                    batch, ready = kind.buffers.sample()  # drawn before the check: the recorded CPU curves' order
                    if not bool(ready.any()):
                        continue
                    batches = [batch]
                for batch in batches:
                    metrics = self._updater(kind, batch).update(batch, ready)
                    if kind.name not in sums:
                        metric_names[kind.name] = list(metrics.keys())
                        sums[kind.name] = [metrics.get(name).clone() for name in metric_names[kind.name]]
                    else:
                        torch._foreach_add_(sums[kind.name], [metrics.get(name) for name in metric_names[kind.name]])
                ready_masks[kind.name] = ready
            done += chunk
        scalars = {}
        for name, totals in sums.items():
            means = dict(zip(metric_names[name], (total / rounds for total in totals), strict=True))
            for node in ready_masks[name].nonzero().flatten().tolist():
                for metric, value in means.items():
                    scalars[f"train/loss/{name}/node_{node}/{metric}"] = value[node]
        self._log(scalars)

    def _clone_warmup(self) -> None:
        """``cloning_steps`` of behaviour cloning of the internal actors on what the warm-up stored (logged as
        ``train/loss/internal/node_<k>/cloning_first`` and ``cloning_last``)."""
        scalars = {}
        for kind in self.agents:
            if kind.name == "internal" and len(kind.buffers):
                first, last = clone_behaviour(kind, self.config.cloning_steps, lr=kind.updater.actor_optimizer.lr)
                for node in kind.buffers.ready().nonzero().flatten().tolist():
                    scalars[f"train/loss/internal/node_{node}/cloning_first"] = first[node]
                    scalars[f"train/loss/internal/node_{node}/cloning_last"] = last[node]
        self.cloned = True
        self._log(scalars)

    def _updater(self, kind: AgentKind, batch: TensorDictBase):
        """The kind's updater, or its CUDA-graph replay (captured on the first batch; the networks, optimiser states
        and buffers it reads are updated in place, so checkpoints see the replayed steps)."""
        if not self.capture_updates:
            return kind.updater
        if kind.name not in self._captured:
            from cgraph_trl.objectives.capture import CudaGraphUpdater

            self._captured[kind.name] = CudaGraphUpdater(kind.updater, batch)
        return self._captured[kind.name]

    def _train_batch(self, batch: TensorDictBase) -> None:
        start = time.perf_counter()
        frames = batch.numel() // self.stack
        steps = self._label_next(batch)
        store_evaluator = not self.controller.random_phase or self.controller.warmup_agents
        self.frames += frames
        counts = self._route(steps, store_evaluator=store_evaluator)
        routed_time = time.perf_counter()
        rounds = 0
        if self.frames >= self.config.learning_starts:
            self.update_credit += frames * self.config.updates_per_frame
            rounds = int(self.update_credit + 1e-9)
            self.update_credit -= rounds
            if rounds:
                self._update(rounds)
        update_time = time.perf_counter()
        scalars = {**self._selector_scalars(steps),
                   **controller_scalars(self.controller.counters(), names=self.controller.node_names),
                   "train/update_rounds": rounds}
        for kind in self.agents:
            scalars[f"train/{kind.name}_transitions"] = counts[kind.name]
            scalars.update(kind.buffer_scalars())
        scalars.update(agent_scalars(self.controller.modules()))
        self.evaluator_choices += self.controller.evaluator_choices.cpu()
        self.controller.reset_counters()
        self._log(scalars)
        self._log({"time/route": routed_time - start, "time/update": update_time - routed_time})

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict[str, float]:
        """Runs the fixed evaluation episodes (one batch, reseeded each time, deterministic policies).

        Returns ``mean_return`` (undiscounted, until each episode's end), ``success_rate`` (episodes that reached
        the goal) and ``mean_length`` [actions]. The training RNG streams are left untouched.
        """
        scores, self.last_eval, _ = rollout(self.controller, self.eval_env, seed=self.config.eval_seed,
                                            max_steps=self.eval_steps, trace_keys=self.trace_keys)
        return scores

    def episode_frames(self, index: int) -> list[Any]:
        """Replays the fixed evaluation episodes of :meth:`evaluate` and returns the pictures of episode ``index``,
        one after the reset and one per action, from the env's ``render``."""
        return rollout(self.controller, self.eval_env, seed=self.config.eval_seed, max_steps=self.eval_steps,
                       render_index=index)[2]

    def _maybe_evaluate(self) -> None:
        if self.frames < self.next_eval:
            return
        start = time.perf_counter()
        self.evaluate()
        self.next_eval = (self.frames // self.config.eval_interval + 1) * self.config.eval_interval
        scalars = self.evaluations.add(self.frames, self.last_eval)
        if self.stack == 1:
            scalars.update(self._task_scalars(self.last_eval))
        else:
            for group, episodes in enumerate(self.run_episodes(self.last_eval)):
                scalars.update({f"eval/group_{group}/{name.removeprefix('eval/')}": value
                                for name, value in self._task_scalars(episodes).items()})
        self._log(scalars)
        self._log({"time/eval": time.perf_counter() - start})
        if self.logger is not None:  # a run stopped by a time limit or a signal keeps every evaluation
            self.logger.flush()

    def run_episodes(self, episodes: Mapping[str, torch.Tensor]) -> list[dict[str, torch.Tensor]]:
        """Each run's block of a stack's evaluation trace, its nodes made run-local (in [0, L)), as one run's trace
        reads to the task's goal classes and quantities (empty blocks for an empty trace)."""
        if not episodes:
            return [{} for _ in range(self.stack)]
        size = self.controller.num_nodes // self.stack
        parts = {key: value.chunk(self.stack) for key, value in episodes.items()}
        return [{**{key: chunks[group] for key, chunks in parts.items()}, "node": parts["node"][group] - group * size}
                for group in range(self.stack)]

    def _task_scalars(self, episodes: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """Success by goal class and the task's own quantities of one evaluation (empty classes are left out)."""
        scalars = {}
        if self.goal_classes is not None:
            success = episodes["success"].float()
            for name, mask in self.goal_classes(episodes["observation"][:, 0]).items():
                if bool(mask.any()):
                    scalars[f"eval/success_by_goal/{name}"] = float(success[mask].mean())
        if self.episode_metrics is not None:
            scalars.update({f"eval/{name}": float(value) for name, value in self.episode_metrics(episodes).items()})
        return scalars

    @property
    def stopped(self) -> bool:
        """Every run solved, and ``stop_after_solved`` evaluations have run since the last of them solved (derived,
        so a resumed run knows it too)."""
        return self.evaluations.stopped(self.config.stop_after_solved)

    # ------------------------------------------------------------------ main loop
    def train(self, *, progress=None) -> dict[str, Any]:
        """Runs until ``total_frames`` training env steps (or early stop once solved); returns :meth:`summary`.

        SIGINT or SIGTERM (a runner's time limit, a scheduler, Ctrl-C) stops it at the next batch boundary: the
        checkpoint is written there, then :class:`~cgraph_trl.errors.TrainingStopped` is raised (a second signal
        interrupts at once). Only in the main thread, where Python delivers signals.

        Keyword Args:
            progress: A tqdm-like bar (``update(n)``, ``set_postfix(dict)``), advanced by env steps.

        Raises:
            TrainingStopped: After a stop signal, once the checkpoint (when the trainer has a path) is written.
        """
        if self._iterator is None:
            self._iterator = iter(self.collector)
        with _stop_requests() as requested:
            self._train_until_done(requested, progress)
        if self.checkpoint_path is not None:
            self.save_checkpoint()
        if not requested:
            self._log_views()
        if self.logger is not None:
            self.logger.flush()
        if requested:
            where = f"; checkpoint {self.checkpoint_path}" if self.checkpoint_path is not None else ""
            raise TrainingStopped(f"signal {requested[0]} at {self.frames} env steps{where}", requested[0])
        return self.summary()

    def _train_until_done(self, requested: list[int], progress) -> None:
        """The collection, update, evaluation and checkpoint loop of :meth:`train`, until done or ``requested``."""
        while self.frames < self.config.total_frames and not self.stopped and not requested:
            self.controller.random_phase = self.frames < self.config.warmup_frames
            if not self.controller.random_phase and self.config.cloning_steps and not self.cloned:
                self._clone_warmup()
            start = time.perf_counter()
            batch = next(self._iterator)
            collected = time.perf_counter()
            before = self.frames
            self._train_batch(batch)
            self._log({"time/collect": collected - start,
                       "time/env_steps_per_s": batch.numel() / max(time.perf_counter() - start, 1e-9)})
            self._maybe_evaluate()
            if progress is not None:
                progress.update(self.frames - before)
                if self.evaluations.steps:
                    progress.set_postfix({"success": f"{np.mean(self.evaluations.success[-1]):.2f}",
                                          "return": f"{np.mean(self.evaluations.returns[-1]):.2f}"})
            if self.next_checkpoint is not None and self.frames >= self.next_checkpoint:
                interval = self.config.checkpoint_interval
                self.next_checkpoint = (self.frames // interval + 1) * interval
                self.save_checkpoint()

    def _log_views(self) -> None:
        """The interpretability pictures: the Evaluator's moves (training, cumulative) and the node along the first
        episode of the last evaluation."""
        if self.logger is None or not self.last_eval:
            return
        names = self.controller.node_names
        self.logger.figure("views/evaluator_moves", evaluator_moves_figure(self.evaluator_choices, names=names),
                           self.frames)
        length = int(self.last_eval["length"][0])
        positions = self.eval_positions(self.last_eval["observation"][0, :length]) if self.eval_positions else None
        self.logger.figure("views/episode_nodes", episode_nodes_figure(
            self.last_eval["node"][0, :length], in_option=self.last_eval["in_option"][0, :length],
            positions=positions, names=names, positions_label=self.positions_label), self.frames)

    def summary(self, run: int | None = None) -> dict[str, Any]:
        """Run summary: steps (per run), evaluations, final and best scores, steps to solve (None if unsolved).

        With stacked runs, ``run=None`` gives one summary per run of the stack under ``"groups"`` (the key the
        summary files keep); an int gives that run's summary, shaped as a one-run trainer's.
        """
        if run is None and self.stack > 1:
            return {"frames": self.frames, "evaluations": len(self.evaluations.steps),
                    "groups": [self.summary(g) for g in range(self.stack)]}
        return {"frames": self.frames, **self.evaluations.summary(run or 0)}

    # ------------------------------------------------------------------ checkpoints
    def _cuda_rng_state(self) -> torch.Tensor | None:
        """The CUDA generator state of a CUDA env's device (the policies sample there), else None."""
        device = torch.device(self.base_env.device)
        return torch.cuda.get_rng_state(device) if device.type == "cuda" else None

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue the same curve (see the module docstring).

        Raises:
            TypeError: The training env has no ``state_dict()``, so the episodes in progress could not be restored.
        """
        if not hasattr(self.base_env, "state_dict"):
            raise TypeError(f"{type(self.base_env).__name__} has no state_dict(): a checkpoint cannot restore the "
                            "episodes in progress")
        return {
            "format": CHECKPOINT_FORMAT,
            "frames": self.frames,
            "update_credit": self.update_credit,
            "next_eval": self.next_eval,
            "next_checkpoint": self.next_checkpoint,
            "evaluations": self.evaluations.state_dict(),
            "last_eval": self.last_eval,
            "episode_return": self.episode_return.cpu().clone(),
            "evaluator_choices": self.evaluator_choices.clone(),
            "controller": self.controller.state_dict(),
            "random_phase": self.controller.random_phase,
            "cloned": self.cloned,
            "agents": {kind.name: {"loss": kind.updater.loss.state_dict(), "optimisers": kind.updater.state_dict(),
                                   "buffers": kind.buffers.state_dict()} for kind in self.agents},
            "router": self.router.state_dict(),
            "env": host_copy(self.base_env.state_dict()),
            "carrier": collector_carrier(self.collector).clone(),
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002 (global stream)
                    "python": random.getstate(), "cuda": self._cuda_rng_state()},
            "logger": self.logger.state_dict() if self.logger is not None else None,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict` into a trainer built with the same components and sizes.

        Raises:
            ValueError: The state is of another format, another number of stacked runs, or lacks an agent kind.
        """
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a GraphTrainer checkpoint of format {CHECKPOINT_FORMAT!r} (found "
                             f"{state.get('format')!r})")
        missing = {kind.name for kind in self.agents} - set(state["agents"])
        if missing:
            raise ValueError(f"the checkpoint has no state for agent kinds {sorted(missing)}")
        self.frames = state["frames"]
        self.update_credit = state["update_credit"]
        self.next_eval = state["next_eval"]
        self.next_checkpoint = state["next_checkpoint"]
        self.evaluations.load_state_dict(state["evaluations"])
        self.last_eval = dict(state["last_eval"])
        self.episode_return = state["episode_return"].to(self.episode_return.device).clone()
        self.evaluator_choices = state["evaluator_choices"].clone()
        self.controller.load_state_dict(state["controller"])
        self.controller.random_phase = state["random_phase"]
        self.cloned = state.get("cloned", self.frames >= self.config.warmup_frames)  # older checkpoints: by frames
        for kind in self.agents:
            saved = state["agents"][kind.name]
            kind.updater.loss.load_state_dict(saved["loss"])
            kind.updater.load_state_dict(saved["optimisers"])
            kind.buffers.load_state_dict(saved["buffers"])
        self.router.load_state_dict(state["router"])
        self.base_env.load_state_dict(restore_like(self.base_env.state_dict(), state["env"]))
        restore_carrier(self.collector, state["carrier"])
        torch.set_rng_state(state["rng"]["torch"])
        if state["rng"].get("cuda") is not None and self._cuda_rng_state() is not None:
            torch.cuda.set_rng_state(state["rng"]["cuda"], torch.device(self.base_env.device))
        np.random.set_state(state["rng"]["numpy"])  # noqa: NPY002 (the global stream a recipe seeds)
        random.setstate(state["rng"]["python"])
        if self.logger is not None and state["logger"] is not None:
            self.logger.load_state_dict(state["logger"])

    def save_checkpoint(self, path: str | Path | None = None) -> Path:
        """Writes :meth:`state_dict` atomically to ``path`` or ``checkpoint_path``."""
        path = Path(path) if path is not None else self.checkpoint_path
        if path is None:
            raise ValueError("no checkpoint path: pass one or build the trainer with checkpoint_path")
        return save_checkpoint(self.state_dict(), path)

    def load_checkpoint(self, path: str | Path) -> None:
        """Restores a checkpoint written by :meth:`save_checkpoint` (a trusted file: it is unpickled).

        Raises:
            CheckpointError: The file is not a readable checkpoint of this trainer (the message names it).
        """
        self.load_state_dict(load_checkpoint(path, required=("format", "frames", "agents")))
