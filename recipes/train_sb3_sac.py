"""Train Stable-Baselines3's SAC, with SB3's own defaults, on one Gymnasium env of a task: the baseline a user
would pick instead of the kit.

The agent is SB3's ``SAC("MlpPolicy", env)`` with SB3's own hyper-parameters (``--sac.*``, defaults copied from
``stable_baselines3.SAC.__init__``, 2.9.2: learning rate 3e-4, buffer 1e6, learning_starts 100, batch 256,
tau 0.005, gamma 0.99, train_freq 1, gradient_steps 1, ent_coef "auto", target entropy "auto", 256x256 networks;
the comparison row keeps them), trained on ONE environment, ``gym.make(task.gym_id)``. Time-outs are not terminal:
the env returns ``truncated`` (not ``terminated``) after its 30 actions, SB3's ``DummyVecEnv`` turns that into
``info["TimeLimit.truncated"]``, and SB3's replay buffer (``handle_timeout_termination=True``, its default)
bootstraps through it.

Evaluation is the kit's, through the kit's code: every ``--collector.eval-interval`` (600) training env steps, an
SB3 callback puts the SB3 actor, as a TensorDict module ``"observation" -> "action"`` (the actor's deterministic
action rescaled to the action space, as ``SAC.predict(obs, deterministic=True)`` computes it), in a one-node
``HierarchicalController`` (graph ``[[0]]``, a Selector that always says node 0, no Evaluator) and runs
``cgraph_trl.evaluation.evaluate_controller`` on the task's batched env of ``--env.eval-episodes`` (100) fixed
episodes, reseeded with the kit's evaluation seed each time; the kit's ``EvaluationRecord`` turns the episodes into
the kit's tags (``eval/mean_return``, ``eval/success_rate``, ``eval/mean_length``, ``eval/rolling_success_rate``,
``eval/rolling_mean_return``, ``eval/steps_to_solve``) and its criterion (rolling mean of 8 evaluations >= 0.9).
The callback runs between two env steps (SB3's ``on_rollout_start``), after the gradient steps of the steps so far,
so the evaluation at step t is the policy trained on t env steps. The run stops
``--collector.stop-after-solved`` (8) evaluations after it is solved, ending SB3's ``learn`` between two steps (no
env step is taken and dropped), or at ``--collector.total-frames``. Evaluation steps are multiples of 600; the kit's
recipes, which collect 240 env steps per batch, evaluate at the first batch end past each multiple (720, 1,200,
1,920...): one evaluation per 600 steps in both.

Seeding: SB3's ``seed`` (python, numpy, torch, action space) is ``--seed``; the env's first reset seed is
10 * seed, as the kit's recipes seed their training env. SB3's own scalars (``rollout/``, ``train/``, ``time/``)
go to the run's TensorBoard events file, next to the kit's (one writer: a reader of ``eval/`` finds one folder).

Resume: every ``--logger.checkpoint-interval`` env steps and at the end, the run folder gets SB3's ``model.zip``
(networks, optimisers, entropy coefficient, step counters, last observation), ``replay_buffer.pkl`` (SB3's pickle
of the whole buffer: ~80 MB at the default 1e6 capacity) and ``checkpoint.pt`` (the evaluation record, the
logger's scalars, the python / numpy / torch RNG states, the action space's RNG, the env's simulator state and
reset generator, the Monitor's episode counters). ``--resume <run_dir>`` loads them (``SAC.load`` +
``load_replay_buffer``) and continues with ``learn(reset_num_timesteps=False)``. Measured by
tests/recipes/test_sb3_recipe.py: a 1,200-step run resumed from its 600-step checkpoint ends with the same
evaluations and the same network parameters, bit for bit, as the same run uninterrupted (CPU). An env without the
kit's ``batched_env.state_dict()`` is reset on resume instead (the episode in progress is cut), and such a resumed
run is not bit-identical.

Run:
    python recipes/train_sb3_sac.py                                   # CartStemContact, seed 0, 150k env steps
    python recipes/train_sb3_sac.py --seed 1 --logger.root runs/compare_cart_stem_contact/sac-sb3-defaults/seed_1
    python recipes/train_sb3_sac.py --resume runs/train_sb3_sac/<timestamp>
Outputs in <root>/train_sb3_sac/<timestamp>/: config.json, TensorBoard events, model.zip, replay_buffer.pkl,
checkpoint.pt, learning_curve.png, summary.json (the kit's recipes' keys; also printed).
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import cgraph_envs
import gymnasium as gym
import numpy as np
import torch
import tqdm
import tyro
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from cgraph_trl.checkpoint import host_copy, restore_like, save_checkpoint
from cgraph_trl.errors import CheckpointError, ConfigError
from cgraph_trl.evaluation import EvaluationRecord, evaluate_controller
from cgraph_trl.experiments.config import ResumableConfig, run_cli
from cgraph_trl.experiments.extras import require_extra
from cgraph_trl.experiments.run_folder import config_markdown, open_run, write_run_outputs
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.selector import RuleSelector
from cgraph_trl.task import env_sizes
from cgraph_trl.trainer import TrainerConfig

stable_baselines3 = require_extra("sb3", needed_by="recipes/train_sb3_sac.py")
from stable_baselines3 import SAC  # noqa: E402  (after the extra is checked)
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.logger import KVWriter, Logger  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

RECIPE = Path(__file__).stem
KIT = TrainerConfig()
"""The kit's evaluation protocol: its evaluation seed, rolling window and success threshold (its defaults)."""
CHECKPOINT_FORMAT = "recipes.train_sb3_sac/1"
MODEL, BUFFER, STATE = "model.zip", "replay_buffer.pkl", "checkpoint.pt"


@dataclasses.dataclass
class SB3SACConfig:
    """SB3 SAC's own defaults (stable_baselines3.SAC.__init__, 2.9.2); the comparison row keeps them."""

    learning_rate: float = 3e-4
    """Adam learning rate of actor, critics and entropy coefficient"""
    buffer_size: int = 1_000_000
    """replay buffer capacity [transitions]"""
    learning_starts: int = 100
    """env steps of uniform actions (no gradient step) at the start"""
    batch_size: int = 256
    """transitions per gradient step"""
    tau: float = 0.005
    """Polyak coefficient of the target critics"""
    gamma: float = 0.99
    """discount"""
    train_freq: int = 1
    """env steps between two training phases"""
    gradient_steps: int = 1
    """gradient steps per training phase (-1: as many as env steps collected)"""
    ent_coef: str = "auto"
    """entropy coefficient: "auto" (learned, starts at 1), "auto_<init>", or a fixed number"""
    target_update_interval: int = 1
    """gradient steps between target-critic updates"""
    target_entropy: str = "auto"
    """target entropy of the learned coefficient: "auto" (-action_dim) or a number"""
    net_arch: tuple[int, ...] = (256, 256)
    """hidden widths of actor and critics (SB3's MlpPolicy default for SAC)"""


@dataclasses.dataclass
class EnvConfig:
    device: Annotated[str, tyro.conf.arg(aliases=("--device",))] = "cpu"
    """torch device of SB3's networks and of the evaluation env (the Gymnasium env steps on the CPU)"""
    eval_episodes: int = 100
    """fixed evaluation episodes, run as one batch on the task's batched env"""


@dataclasses.dataclass
class CollectorConfig:
    total_frames: Annotated[int, tyro.conf.arg(aliases=("--total-frames",))] = 150_000
    """training env steps of the whole run (cap)"""
    eval_interval: int = 600
    """env steps between evaluations"""
    stop_after_solved: int | None = 8
    """stop this many evaluations after solving (rolling success >= 0.9); None runs to total_frames"""


@dataclasses.dataclass
class LoggerConfig:
    root: str | None = None
    """folder that holds <recipe>/<timestamp>/ (None: the repository's runs/)"""
    checkpoint_interval: Annotated[int, tyro.conf.arg(aliases=("--checkpoint-interval",))] = 6000
    """env steps between checkpoints (one is always written at the end; 0: only then)"""
    progress: bool = True
    """show a progress bar"""


@dataclasses.dataclass
class Config(ResumableConfig):
    """Stable-Baselines3's SAC with its own defaults, evaluated with the kit's protocol."""

    task: str = "cart_stem_contact"
    """task name (cgraph_envs.make_task): its Gymnasium face trains, its batched env evaluates"""
    gym_id: str | None = None
    """Gymnasium id of the training env (None: the task's gym_id)"""
    seed: int = 0
    """SB3's seed (python, numpy, torch, action space); the env's first reset seed is 10 * seed"""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)
    sac: SB3SACConfig = dataclasses.field(default_factory=SB3SACConfig)


def check_config(config: Config) -> None:
    """Raises ConfigError naming the flag of the first out-of-range value."""

    def whole(value: Any, low: int) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= low

    checks = [
        ("--seed", config.seed, 0),
        ("--collector.total-frames", config.collector.total_frames, 1),
        ("--collector.eval-interval", config.collector.eval_interval, 1),
        ("--env.eval-episodes", config.env.eval_episodes, 1),
        ("--logger.checkpoint-interval", config.logger.checkpoint_interval, 0),
        ("--sac.buffer-size", config.sac.buffer_size, 1),
        ("--sac.learning-starts", config.sac.learning_starts, 0),
        ("--sac.batch-size", config.sac.batch_size, 1),
        ("--sac.train-freq", config.sac.train_freq, 1),
        ("--sac.gradient-steps", config.sac.gradient_steps, -1),
        ("--sac.target-update-interval", config.sac.target_update_interval, 1),
    ]
    if config.collector.stop_after_solved is not None:
        checks.append(("--collector.stop-after-solved", config.collector.stop_after_solved, 0))
    if config.extend_to is not None:
        checks.append(("--extend-to", config.extend_to, 1))
    for flag, value, low in checks:
        if not whole(value, low):
            raise ConfigError(f"{flag} must be an integer >= {low}, got {value!r}")
    if not config.sac.net_arch or not all(whole(width, 1) for width in config.sac.net_arch):
        raise ConfigError(f"--sac.net-arch must be positive widths, got {config.sac.net_arch!r}")


def number_or_text(value: str) -> float | str:
    """SB3's ``ent_coef`` / ``target_entropy``: a float if the text is a number, else the text ("auto", "auto_0.1")."""
    try:
        return float(value)
    except ValueError:
        return value


# ---------------------------------------------------------------------------------------------- environments
def make_envs(config: Config) -> tuple[str, DummyVecEnv, Monitor, EnvBase]:
    """The task's Gymnasium id, SB3's one-env VecEnv of it (Monitor-wrapped, as SB3 would), its Monitor, and the
    task's batched evaluation env of ``eval_episodes`` environments (seed 0; reseeded before each evaluation).

    Raises:
        ConfigError: An unknown task, a task without a Gymnasium face, an id Gymnasium cannot make, or a Gymnasium
            env whose spaces differ from the batched env's.
    """
    try:
        task = cgraph_envs.make_task(config.task)
    except ValueError as error:
        raise ConfigError(str(error)) from None
    gym_id = config.gym_id or task.gym_id
    if gym_id is None:
        raise ConfigError(f"task {config.task!r} has no Gymnasium face (GraphTask.gym_id): pass --gym-id")
    try:
        monitor = Monitor(gym.make(gym_id))
    except (gym.error.Error, ImportError) as error:
        raise ConfigError(f"--gym-id: Gymnasium cannot make {gym_id!r} ({error})") from None
    eval_env = task.make_env(config.env.eval_episodes, device=config.env.device, seed=0)
    sizes = env_sizes(eval_env)
    if (sizes.obs_dim,) != monitor.observation_space.shape or (sizes.action_dim,) != monitor.action_space.shape:
        raise ConfigError(f"the Gymnasium env {gym_id!r} ({monitor.observation_space}, {monitor.action_space}) does "
                          f"not match task {config.task!r}'s batched env ({sizes})")
    return gym_id, DummyVecEnv([lambda: monitor]), monitor, eval_env


# ---------------------------------------------------------------------------------------------- evaluation
class SB3DeterministicActor(nn.Module):
    """SB3 SAC's deterministic action in torch: the actor's squashed mean rescaled to the action space, as
    ``SAC.predict(obs, deterministic=True)`` computes it (``unscale_action``; its clip is then a no-op)."""

    def __init__(self, policy) -> None:
        super().__init__()
        self.policy = policy
        space = policy.action_space
        self.register_buffer("low", torch.as_tensor(space.low, dtype=torch.float32, device=policy.device))
        self.register_buffer("high", torch.as_tensor(space.high, dtype=torch.float32, device=policy.device))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        scaled = self.policy.actor(observation.to(self.low.device, torch.float32), deterministic=True)
        return self.low + 0.5 * (scaled + 1.0) * (self.high - self.low)


def single_node(observation: torch.Tensor) -> torch.Tensor:
    """The Selector of a one-node graph: every state is in node 0."""
    return torch.zeros(observation.shape[:-1], dtype=torch.long, device=observation.device)


def make_evaluation(policy, eval_env: EnvBase) -> Callable[[], tuple[dict[str, float], dict[str, torch.Tensor]]]:
    """The kit's evaluation of an SB3 policy: a one-node controller around it, run by ``evaluate_controller`` on
    the batched env (reseeded with the kit's evaluation seed, deterministic actions, the caller's RNGs untouched).
    Returns ``evaluate() -> (scores, episodes)``, as ``evaluate_controller``."""
    graph = ConfigurationGraph([[0]], identifier_dim=1, names=("all",))
    actor = TensorDictModule(SB3DeterministicActor(policy), in_keys=["observation"], out_keys=["action"])
    selector = RuleSelector(single_node, in_keys=["observation"], num_nodes=1)
    controller = HierarchicalController(graph, selector, None, [actor], [None], action_spec=eval_env.action_spec)
    env = TransformedEnv(eval_env, Compose(InitTracker(), controller.make_primer(eval_env.device)))
    max_steps = env_sizes(eval_env).max_episode_steps

    def evaluate() -> tuple[dict[str, float], dict[str, torch.Tensor]]:
        training = policy.training
        policy.set_training_mode(False)
        try:
            return evaluate_controller(controller, env, seed=KIT.eval_seed, max_steps=max_steps)
        finally:
            policy.set_training_mode(training)

    return evaluate


class _Stop(Exception):
    """Ends SB3's ``learn`` between two env steps (an SB3 callback can stop it only after a step, which SB3 then
    drops from the buffer)."""


class KitEvaluation(BaseCallback):
    """SB3 callback: the kit's evaluation every ``eval_interval`` training env steps (the kit's tags into
    ``logger``), the stop ``stop_after_solved`` evaluations after solving, and a checkpoint every
    ``checkpoint_interval`` env steps (``save()``).

    Both run in ``on_rollout_start`` (between two env steps, after the gradient steps of the last one) and, for the
    evaluation, at the end of training; ``on_step`` only advances the progress bar.
    """

    def __init__(self, evaluate, logger: TrainingLogger, *, eval_interval: int, stop_after_solved: int | None,
                 checkpoint_interval: int, save: Callable[[], None], bar=None) -> None:
        super().__init__(verbose=0)
        self.evaluate, self.kit_logger, self.save, self.bar = evaluate, logger, save, bar
        self.eval_interval, self.stop_after_solved = eval_interval, stop_after_solved
        self.checkpoint_interval = checkpoint_interval
        self.record = EvaluationRecord(1, window=KIT.solve_window, threshold=KIT.solve_threshold)
        self.next_eval = eval_interval
        self.next_checkpoint = checkpoint_interval or None

    @property
    def frames(self) -> int:
        return int(self.model.num_timesteps)

    @property
    def stopped(self) -> bool:
        """Solved, and ``stop_after_solved`` evaluations have run since (derived, so a resumed run knows it)."""
        return self.record.stopped(self.stop_after_solved)

    def state_dict(self) -> dict[str, Any]:
        return {"record": self.record.state_dict(), "next_eval": self.next_eval}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.record.load_state_dict(state["record"])
        self.next_eval = state["next_eval"]
        interval = self.checkpoint_interval
        self.next_checkpoint = (self.frames // interval + 1) * interval if interval else None

    # -------------------------------------------------------------- SB3 hooks
    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.model.n_envs)
        return True

    def _on_rollout_start(self) -> None:
        self.maybe_evaluate()
        if self.stopped:
            raise _Stop
        if self.next_checkpoint is not None and self.frames >= self.next_checkpoint:
            self.next_checkpoint = (self.frames // self.checkpoint_interval + 1) * self.checkpoint_interval
            self.save()

    def _on_training_end(self) -> None:
        self.maybe_evaluate()

    # -------------------------------------------------------------- evaluation
    def maybe_evaluate(self) -> None:
        frames = self.frames
        if frames < self.next_eval:
            return
        start = time.perf_counter()
        scores, episodes = self.evaluate()
        self.next_eval = (frames // self.eval_interval + 1) * self.eval_interval
        self.kit_logger.scalars(self.record.add(frames, episodes), frames)
        self.kit_logger.scalar("time/eval", time.perf_counter() - start, frames)
        if self.bar is not None:
            self.bar.set_postfix({"success": f"{scores['success_rate']:.2f}", "return": f"{scores['mean_return']:.2f}"})

    def summary(self) -> dict[str, Any]:
        """The kit's run summary (``GraphTrainer.summary``'s keys)."""
        return {"frames": self.frames, **self.record.summary(0)}


class SummaryWriterFormat(KVWriter):
    """SB3's logger output into the kit's TensorBoard writer: SB3's own tags, in the run's one events file."""

    def __init__(self, writer) -> None:
        self.writer = writer

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        for key, value in key_values.items():
            if "tensorboard" in (key_excluded.get(key) or ()):
                continue
            if isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool):
                self.writer.add_scalar(key, float(value), global_step=int(step))

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------- checkpoints
MONITOR_FIELDS = ("rewards", "episode_returns", "episode_lengths", "episode_times", "total_steps")


def batched_env_of(monitor: Monitor) -> Any:
    """The kit's batched env under a Gymnasium face (``batched_env``, with ``state_dict``), else None."""
    batched = getattr(monitor.unwrapped, "batched_env", None)
    return batched if batched is not None and hasattr(batched, "state_dict") else None


def write_checkpoint(run_dir: Path, model: SAC, monitor: Monitor, callback: KitEvaluation,
                     logger: TrainingLogger) -> None:
    """Writes model.zip, replay_buffer.pkl and checkpoint.pt (each under a temporary name first, then renamed;
    checkpoint.pt last: resume checks that the three agree)."""
    model.save(run_dir / "model.saving.zip")
    model.save_replay_buffer(run_dir / "replay_buffer.saving.pkl")
    batched = batched_env_of(monitor)
    device = torch.device(model.device)
    state = {
        "format": CHECKPOINT_FORMAT,
        "frames": int(model.num_timesteps),
        "buffer_pos": int(model.replay_buffer.pos),
        "evaluation": callback.state_dict(),
        "logger": logger.state_dict(),
        "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002 (SB3's stream)
                "python": random.getstate(),
                "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
                "action_space": model.action_space.np_random.bit_generator.state},
        "env": host_copy(batched.state_dict()) if batched is not None else None,
        "monitor": {name: getattr(monitor, name) for name in MONITOR_FIELDS},
    }
    (run_dir / "model.saving.zip").replace(run_dir / MODEL)
    (run_dir / "replay_buffer.saving.pkl").replace(run_dir / BUFFER)
    save_checkpoint(state, run_dir / STATE)
    logger.flush()


def restore(run_dir: Path, state: dict[str, Any], vec_env: DummyVecEnv, monitor: Monitor, device: str) -> SAC:
    """SB3's model and replay buffer from the run folder, then the env and Monitor states of checkpoint.pt (the RNG
    states: :func:`restore_rng`).

    Raises:
        CheckpointError: Another format, a missing file, or files of different steps (a save was interrupted).
    """
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{run_dir / STATE} is not a {RECIPE} checkpoint (format {state.get('format')!r})")
    for name in (MODEL, BUFFER):
        if not (run_dir / name).is_file():
            raise CheckpointError(f"cannot resume: {run_dir / name} is missing")
    model = SAC.load(run_dir / MODEL, env=vec_env, device=device, force_reset=False)  # keep its last observation
    model.load_replay_buffer(run_dir / BUFFER)
    if int(model.num_timesteps) != state["frames"] or int(model.replay_buffer.pos) != state["buffer_pos"]:
        raise CheckpointError(f"cannot resume: {MODEL} ({model.num_timesteps} env steps), {BUFFER} and {STATE} "
                              f"({state['frames']}) are of different steps (a save was interrupted)")
    vec_env.reset()  # Gymnasium's order check; the episode in progress comes back from the env state below
    batched = batched_env_of(monitor)
    if state["env"] is not None and batched is not None:
        batched.load_state_dict(restore_like(batched.state_dict(), state["env"]))
        for name, value in state["monitor"].items():
            setattr(monitor, name, value)
    else:  # no env state: a new episode (the one in progress is cut)
        model._last_obs = vec_env.reset()
        model._last_episode_starts = np.ones((vec_env.num_envs,), dtype=bool)
    return model


def restore_rng(rng: dict[str, Any], model: SAC) -> None:
    """The RNG states of a checkpoint; called last before ``learn`` (``SAC.load`` reseeds python, numpy, torch and
    the action space with the run's seed, and building the evaluation controller draws from torch)."""
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])  # noqa: NPY002
    random.setstate(rng["python"])
    if rng["cuda"] is not None:
        torch.cuda.set_rng_state(rng["cuda"], torch.device(model.device))
    model.action_space.np_random.bit_generator.state = rng["action_space"]


# ---------------------------------------------------------------------------------------------- main
def main(config: Config) -> dict[str, Any]:
    check_config(config)
    root = Path(config.logger.root) if config.logger.root else Path(__file__).resolve().parents[1] / "runs"
    envs = make_envs(config) if config.resume is None else None  # a bad task fails before a run folder is made
    run_dir, config, state = open_run(RECIPE, config, root=root, resume=config.resume, extend_to=config.extend_to)
    gym_id, vec_env, monitor, eval_env = envs or make_envs(config)
    device = config.env.device

    # ---------------------------------------------------------------- SB3's SAC (its defaults), or the checkpoint
    sac = config.sac
    if state is None:
        model = SAC("MlpPolicy", vec_env, learning_rate=sac.learning_rate, buffer_size=sac.buffer_size,
                    learning_starts=sac.learning_starts, batch_size=sac.batch_size, tau=sac.tau, gamma=sac.gamma,
                    train_freq=sac.train_freq, gradient_steps=sac.gradient_steps,
                    ent_coef=number_or_text(sac.ent_coef), target_update_interval=sac.target_update_interval,
                    target_entropy=number_or_text(sac.target_entropy),
                    policy_kwargs={"net_arch": list(sac.net_arch)}, seed=config.seed, device=device, verbose=0)
        vec_env.seed(10 * config.seed)  # the first reset's seed (SB3 set it to --seed), as the kit seeds its envs
    else:
        model = restore(run_dir, state, vec_env, monitor, device)
    logger = TrainingLogger(run_dir, purge_step=state["frames"] + 1 if state else None)
    if state is None:
        logger.text("config", config_markdown(dataclasses.asdict(config)))
    else:
        logger.load_state_dict(state["logger"])
    model.set_logger(Logger(None, [SummaryWriterFormat(logger.writer)]))

    # ---------------------------------------------------------------- training, evaluated with the kit's protocol
    total = config.collector.total_frames
    with tqdm.tqdm(total=total, initial=int(model.num_timesteps), unit="step", disable=not config.logger.progress,
                   desc=RECIPE) as bar:
        callback = KitEvaluation(make_evaluation(model.policy, eval_env), logger,
                                 eval_interval=config.collector.eval_interval,
                                 stop_after_solved=config.collector.stop_after_solved,
                                 checkpoint_interval=config.logger.checkpoint_interval,
                                 save=lambda: write_checkpoint(run_dir, model, monitor, callback, logger), bar=bar)
        callback.init_callback(model)
        if state is not None:
            callback.load_state_dict(state["evaluation"])
            restore_rng(state["rng"], model)
        started = time.perf_counter()
        remaining = total - int(model.num_timesteps)
        if remaining > 0 and not callback.stopped:
            try:
                model.learn(remaining, callback=callback, reset_num_timesteps=state is None, log_interval=4)
            except _Stop:
                pass
        wall_clock = time.perf_counter() - started
    write_checkpoint(run_dir, model, monitor, callback, logger)
    logger.close()

    summary = {"recipe": RECIPE, "run_dir": str(run_dir), "seed": config.seed, "task": config.task, "gym_id": gym_id,
               "stable_baselines3": stable_baselines3.__version__, **callback.summary()}
    write_run_outputs(run_dir, summary, window=KIT.solve_window, threshold=KIT.solve_threshold)
    print(json.dumps(summary, indent=2))
    solved = summary["steps_to_solve"]
    print(f"{'solved' if solved else 'not solved'} (rolling success >= {KIT.solve_threshold} over "
          f"{KIT.solve_window} evaluations){f' at {solved:,} env steps' if solved else ''}; trained "
          f"{summary['frames']:,} env steps in {wall_clock / 60:.1f} min (this process)")
    return summary


if __name__ == "__main__":
    run_cli(main, Config, prog=RECIPE)
