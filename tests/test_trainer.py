"""Tests of the GraphTrainer: schedule, evaluation, steps to solve, checkpoint/resume equality, learning."""

from __future__ import annotations

import math
import os
import signal

import pytest
import torch
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.mdp import config_rule
from torchrl.envs.utils import step_mdp

from cgraph_trl.agents import SACSettings, make_sac_agent_kind
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.errors import CheckpointError, TrainingStopped
from cgraph_trl.evaluation import steps_to_solve
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TAG_GROUPS, TrainingLogger
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.qp import QPInternalAgent
from cgraph_trl.modules.selector import BlockSelector, RuleSelector
from cgraph_trl.trainer import GraphTrainer, TrainerConfig

TINY = SACSettings(num_cells=16, depth=1, batch_size=8, capacity=10_000)


def _graph_trainer(tmp_path, *, seed: int, config: TrainerConfig, num_envs: int = 2, eval_envs: int = 3,
                   log: bool = True) -> GraphTrainer:
    """The three-node graph agent (rule Selector, SAC internal/external agents, learned Evaluators), tiny sizes."""
    torch.manual_seed(seed)
    graph = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=4)
    kinds, policies = zip(*(make_sac_agent_kind(name, graph, obs_dim=8, action_dim=1, settings=TINY)
                            for name in ("external", "internal", "evaluator")), strict=True)
    external, internal, evaluator = policies
    env = CartStemContactEnv(num_envs, seed=seed + 1)
    controller = HierarchicalController(graph, RuleSelector(config_rule, in_keys=["observation"],
                                                            num_nodes=3),
                                        evaluator, [internal] * 3, [external] * 3, action_spec=env.action_spec)
    router = TransitionRouter(graph, num_envs, obs_dim=8, action_dim=1)
    logger = TrainingLogger(tmp_path / "events") if log else None
    return GraphTrainer(env, CartStemContactEnv(eval_envs, seed=seed + 2), controller, router, kinds, config=config,
                        logger=logger, checkpoint_path=tmp_path / "checkpoint.pt")


def _numbers(trainer: GraphTrainer) -> dict[str, list[tuple[int, float]]]:
    """Every logged scalar except wall-clock timings."""
    return {tag: points for tag, points in trainer.logger.history.items() if not tag.startswith("time/")}


def test_steps_to_solve_uses_full_rolling_windows():
    """Steps to solve is the first step whose mean over the last `window` evaluations reaches the threshold."""
    steps = [600 * (k + 1) for k in range(6)]
    rates = [0.0, 1.0, 1.0, 0.9, 0.8, 1.0]
    assert steps_to_solve(steps, rates, window=3, threshold=0.9) == 2400  # (1 + 1 + 0.9) / 3 >= 0.9
    assert steps_to_solve(steps, rates, window=8, threshold=0.9) is None  # no full window yet
    assert steps_to_solve(steps, [1.0] * 6, window=1, threshold=0.9) == 600


def test_config_rejects_bad_values():
    """A zero batch length or a negative update ratio raises a ValueError naming the field."""
    with pytest.raises(ValueError, match="steps_per_batch"):
        TrainerConfig(steps_per_batch=0)
    with pytest.raises(ValueError, match="updates_per_frame"):
        TrainerConfig(updates_per_frame=-1.0)


def test_schedule_warmup_updates_and_evaluation(tmp_path):
    """Warm-up stores no Evaluator transition, update rounds follow the 1/6 ratio, evaluations every interval."""
    config = TrainerConfig(total_frames=80, steps_per_batch=10, warmup_frames=40, eval_interval=40)
    trainer = _graph_trainer(tmp_path, seed=0, config=config)
    summary = trainer.train()
    history = trainer.logger.history
    evaluator_counts = [value for _, value in history["train/evaluator_transitions"]]
    assert evaluator_counts[:2] == [0.0, 0.0] and sum(evaluator_counts[2:]) > 0
    rounds = [value for _, value in history["train/update_rounds"]]
    assert sum(rounds) == 80 // 6  # 20 env steps per batch at 1/6: the fractional credit carries over
    assert summary["eval_steps"] == [40, 80] and summary["frames"] == 80
    assert all(-30.0 <= value <= 0.0 for value in summary["eval_mean_return"])
    assert (tmp_path / "checkpoint.pt").exists()
    assert any(tag.startswith("train/loss/internal/node_") for tag in history)
    assert {tag.split("/")[0] for tag in history} <= set(TAG_GROUPS)  # TensorBoard's order: success first


def test_a_warmup_where_the_agents_act_stores_the_evaluators_transitions(tmp_path):
    """With the controller's warmup_agents the random Evaluator's transitions are stored in the warm-up (without it,
    none: test_schedule_warmup_updates_and_evaluation)."""
    config = TrainerConfig(total_frames=40, steps_per_batch=10, warmup_frames=40, eval_interval=40)
    trainer = _graph_trainer(tmp_path, seed=0, config=config)
    trainer.controller.warmup_agents = True
    trainer.train()
    evaluator_counts = [value for _, value in trainer.logger.history["train/evaluator_transitions"]]
    assert len(evaluator_counts) == 2 and sum(evaluator_counts) > 0, evaluator_counts


def test_the_logged_scalars_are_what_each_agent_says_it_logs(tmp_path):
    """Each learned kind logs its buffer sizes; a controller module with logged_scalars (QP agents, however deeply
    nested) adds its own tags, summed over the modules; without one there is no qp/ tag."""
    config = TrainerConfig(total_frames=20, steps_per_batch=10, warmup_frames=20, eval_interval=20)
    plain = _graph_trainer(tmp_path / "plain", seed=0, config=config)
    plain.train()
    assert not any(tag.startswith("qp/") for tag in plain.logger.history)
    internal = next(kind for kind in plain.agents if kind.name == "internal")
    assert plain.logger.history["train/buffer/internal/node_1/size"][-1][1] == float(internal.buffers.lengths()[1])

    trainer = _graph_trainer(tmp_path / "qp", seed=0, config=config)
    solvers = [QPInternalAgent(), QPInternalAgent()]
    solvers[0].fallbacks += 2
    solvers[1].fallbacks += 3
    trainer.controller.solvers = torch.nn.ModuleList([solvers[0], torch.nn.Sequential(solvers[1])])
    trainer.train()
    assert [value for _, value in trainer.logger.history["qp/fallbacks"]] == [5.0]  # one batch


def test_evaluation_is_reproducible_and_leaves_training_rng_untouched(tmp_path):
    """Two evaluations of the same policy give identical numbers and do not move torch's global RNG."""
    trainer = _graph_trainer(tmp_path, seed=0, config=TrainerConfig(total_frames=20, steps_per_batch=10),
                             log=False)
    state = torch.get_rng_state()
    first, second = trainer.evaluate(), trainer.evaluate()
    assert first == second
    assert torch.equal(state, torch.get_rng_state())
    assert math.isfinite(first["mean_return"]) and 0.0 <= first["success_rate"] <= 1.0


def test_resume_from_checkpoint_continues_the_same_curve(tmp_path):
    """K steps in one go and K/2 + checkpoint + rebuild + resume + K/2 log identical numbers (same seed, CPU)."""
    config = dict(steps_per_batch=10, warmup_frames=20, eval_interval=20)
    straight = _graph_trainer(tmp_path / "straight", seed=3, config=TrainerConfig(total_frames=80, **config))
    straight.train()

    first = _graph_trainer(tmp_path / "resumed", seed=3, config=TrainerConfig(total_frames=40, **config))
    first.train()
    checkpoint = first.save_checkpoint(tmp_path / "half.pt")
    # A different seed at rebuild: everything that matters must come from the checkpoint.
    resumed = _graph_trainer(tmp_path / "resumed2", seed=99, config=TrainerConfig(total_frames=80, **config))
    resumed.load_checkpoint(checkpoint)
    resumed.train()

    assert _numbers(resumed) == _numbers(straight)
    for kind_a, kind_b in zip(straight.agents, resumed.agents, strict=True):
        for (name, a), (_, b) in zip(kind_a.updater.loss.state_dict().items(),
                                     kind_b.updater.loss.state_dict().items(), strict=True):
            assert torch.equal(a, b), name


class _SignalsAt:
    """A progress-bar stand-in that sends this process ``count`` signals once the trainer has passed ``frames``."""

    def __init__(self, trainer: GraphTrainer, frames: int, signum: int, count: int = 1) -> None:
        self.trainer, self.frames, self.signum, self.left = trainer, frames, signum, count

    def update(self, steps: int) -> None:
        while self.left and self.trainer.frames >= self.frames:
            self.left -= 1
            os.kill(os.getpid(), self.signum)

    def set_postfix(self, postfix: dict) -> None:
        pass


def test_a_stop_signal_checkpoints_at_a_batch_boundary_and_the_resumed_run_continues_the_same_curve(tmp_path):
    """SIGTERM after the batch that reaches 40 env steps: training stops there, writes its checkpoint and raises
    TrainingStopped naming the signal and the step; the previous handler is back; the run resumed from that
    checkpoint logs the numbers of an uninterrupted run. Two SIGINTs interrupt at once (KeyboardInterrupt)."""
    config = dict(steps_per_batch=10, warmup_frames=20, eval_interval=20)
    straight = _graph_trainer(tmp_path / "straight", seed=3, config=TrainerConfig(total_frames=80, **config))
    straight.train()
    stopped = _graph_trainer(tmp_path / "stopped", seed=3, config=TrainerConfig(total_frames=80, **config))
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingStopped, match=f"signal {int(signal.SIGTERM)} at 40 env steps; checkpoint") as stop:
        stopped.train(progress=_SignalsAt(stopped, 40, signal.SIGTERM))
    assert stop.value.signum == signal.SIGTERM and stopped.frames == 40
    assert signal.getsignal(signal.SIGTERM) is handler
    resumed = _graph_trainer(tmp_path / "resumed", seed=99, config=TrainerConfig(total_frames=80, **config))
    resumed.load_checkpoint(tmp_path / "stopped" / "checkpoint.pt")
    assert resumed.frames == 40
    resumed.train()
    assert _numbers(resumed) == _numbers(straight)
    twice = _graph_trainer(tmp_path / "twice", seed=3, config=TrainerConfig(total_frames=80, **config), log=False)
    handler = signal.getsignal(signal.SIGINT)  # SIG_IGN where pytest runs in the background (nohup ... &)
    with pytest.raises(KeyboardInterrupt) as interrupt:
        twice.train(progress=_SignalsAt(twice, 20, signal.SIGINT, count=2))
    assert not isinstance(interrupt.value, TrainingStopped) and twice.frames == 20
    assert signal.getsignal(signal.SIGINT) is handler


def _random_policy_return(eval_env: CartStemContactEnv, seed: int) -> float:
    """Mean return of uniform random actions on the evaluation episodes (the baseline to beat)."""
    generator = torch.Generator().manual_seed(0)
    eval_env.set_seed(seed)
    td = eval_env.reset()
    n = eval_env.num_envs
    alive, returns = torch.ones(n, dtype=torch.bool), torch.zeros(n)
    for _ in range(eval_env.max_episode_steps):
        td["action"] = torch.rand(n, 1, generator=generator) * 2 - 1
        td = eval_env.step(td)
        returns += torch.where(alive, td["next", "reward"].squeeze(-1), 0.0)
        alive &= ~td["next", "done"].squeeze(-1)
        td = step_mdp(td)
    return float(returns.mean())


def test_stop_after_solved_is_derived_so_a_resumed_run_stays_stopped(tmp_path):
    """Solved, then `stop_after_solved` evaluations later the run stops; a trainer restored from it trains nothing."""
    config = TrainerConfig(total_frames=400, steps_per_batch=10, warmup_frames=20, eval_interval=20,
                           solve_threshold=0.0, solve_window=1, stop_after_solved=2)
    trainer = _graph_trainer(tmp_path, seed=0, config=config, log=False)
    summary = trainer.train()
    assert trainer.stopped and summary["frames"] < 400
    assert len(summary["eval_steps"]) - 1 - summary["eval_steps"].index(summary["steps_to_solve"]) == 2
    resumed = _graph_trainer(tmp_path, seed=5, config=config, log=False)
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.stopped and resumed.train()["frames"] == summary["frames"]


def test_one_node_sac_improves_over_the_random_policy():
    """The one-node SAC baseline ([[0]], Evaluator always stays) beats random actions' eval return clearly."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0]], identifier_dim=4)
    settings = SACSettings(num_cells=64, depth=2, batch_size=64, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3)
    kind, policy = make_sac_agent_kind("internal", graph, obs_dim=8, action_dim=1, settings=settings)
    env, eval_env = CartStemContactEnv(8, seed=1), CartStemContactEnv(20, seed=2)
    selector = RuleSelector(lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.long), in_keys=["observation"],
                            num_nodes=1)
    controller = HierarchicalController(graph, selector, None, [policy], [None], action_spec=env.action_spec)
    config = TrainerConfig(total_frames=2400, updates_per_frame=0.5)
    random_return = _random_policy_return(eval_env, config.eval_seed)
    trainer = GraphTrainer(env, eval_env, controller, TransitionRouter(graph, 8, obs_dim=8, action_dim=1), [kind],
                           config=config)
    summary = trainer.train()
    assert max(summary["eval_mean_return"][-2:]) > random_return + 3.0, (random_return, summary["eval_mean_return"])


def _stacked_sac_trainer(tmp_path, *, runs: int, config: TrainerConfig, device: str = "cpu",
                         capture_updates: bool | None = None) -> GraphTrainer:
    """``runs`` one-node SAC baselines stacked in one trainer: disjoint nodes, 2 training envs and 3 episodes each."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[node] for node in range(runs)], identifier_dim=1)
    kind, policy = make_sac_agent_kind("internal", graph, obs_dim=8, action_dim=1, settings=TINY, device=device)
    one_node = RuleSelector(lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.long, device=obs.device),
                            in_keys=["observation"], num_nodes=1)
    env = CartStemContactEnv(2 * runs, seed=1, device=device)
    controller = HierarchicalController(graph, BlockSelector(one_node, stack=runs), None, [policy] * runs,
                                        [None] * runs, action_spec=env.action_spec).to(device)
    return GraphTrainer(env, CartStemContactEnv(3 * runs, seed=2, device=device), controller,
                        TransitionRouter(graph, 2 * runs, obs_dim=8, action_dim=1, device=device), [kind],
                        config=config, logger=TrainingLogger(tmp_path / "events"), stack=runs,
                        capture_updates=capture_updates, checkpoint_path=tmp_path / "checkpoint.pt")


def test_stacked_runs_keep_to_their_own_nodes_and_count_per_run(tmp_path):
    """Three stacked runs: every count is per run, each run's transitions fill only its node's buffer, and the
    evaluation is scored per run (its block of 3 episodes) under eval/group_<g>/."""
    config = TrainerConfig(total_frames=60, steps_per_batch=10, warmup_frames=20, eval_interval=20)
    trainer = _stacked_sac_trainer(tmp_path, runs=3, config=config)
    summary = trainer.train()
    assert trainer.frames == 60 and [s["eval_steps"] for s in summary["groups"]] == [[20, 40, 60]] * 3
    buffers = trainer.agents[0].buffers
    assert buffers.lengths().tolist() == [60, 60, 60]  # 2 envs x 30 steps of each run, nothing crossed over
    for node, buffer in enumerate(buffers.buffers):
        stored = buffer.storage.get(torch.arange(len(buffer)))
        assert bool((stored.get("node") == node).all()) and bool((stored.get(("next", "node")) == node).all())
    rounds = sum(value for _, value in trainer.logger.history["train/update_rounds"])
    assert rounds == 60 // 6  # per-run frames at 1/6: one round steps all three agents
    episodes = trainer.last_eval
    for group in range(3):
        points = trainer.logger.history[f"eval/group_{group}/success_rate"]
        assert [step for step, _ in points] == [20, 40, 60]
        returns = [value for _, value in trainer.logger.history[f"eval/group_{group}/mean_return"]]
        assert returns[-1] == pytest.approx(float(episodes["episode_return"][3 * group:3 * group + 3].mean()))
    assert summary["groups"][0]["eval_mean_return"] != summary["groups"][1]["eval_mean_return"]


def test_groups_must_divide_the_env_batches(tmp_path):
    """Five training envs cannot hold two runs: the error names the env and the group count."""
    graph = ConfigurationGraph([[0], [1]], identifier_dim=1)
    kind, policy = make_sac_agent_kind("internal", graph, obs_dim=8, action_dim=1, settings=TINY)
    one_node = RuleSelector(lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.long, device=obs.device),
                            in_keys=["observation"], num_nodes=1)
    env = CartStemContactEnv(5, seed=1)
    controller = HierarchicalController(graph, BlockSelector(one_node, stack=2), None, [policy] * 2, [None] * 2,
                                        action_spec=env.action_spec)
    with pytest.raises(ValueError, match="training env holds 5 environments, not a multiple of stack=2"):
        GraphTrainer(env, CartStemContactEnv(4, seed=2), controller, TransitionRouter(graph, 5, obs_dim=8,
                     action_dim=1), [kind], config=TrainerConfig(total_frames=20), stack=2)
    with pytest.raises(ValueError, match="capture_updates needs a CUDA env"):
        GraphTrainer(CartStemContactEnv(4, seed=1), CartStemContactEnv(4, seed=2), controller,
                     TransitionRouter(graph, 4, obs_dim=8, action_dim=1), [kind], config=TrainerConfig(total_frames=20),
                     stack=2, capture_updates=True)


@pytest.mark.parametrize("content", [b"garbage\n", b"", "not a dict"])
def test_a_corrupt_checkpoint_is_named_and_explained(tmp_path, content):
    """Loading a file that is not a checkpoint (garbage, empty, a pickle of something else) raises CheckpointError
    naming the file, and the trainer's state is untouched."""
    config = TrainerConfig(total_frames=20, steps_per_batch=10, warmup_frames=20, eval_interval=20)
    trainer = _graph_trainer(tmp_path, seed=0, config=config, log=False)
    path = tmp_path / "bad" / "checkpoint.pt"
    path.parent.mkdir()
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(CheckpointError, match=f"{path}.*not a valid checkpoint"):
        trainer.load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        trainer.load_checkpoint(tmp_path / "missing.pt")
    assert trainer.frames == 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_training_on_cuda_replays_captured_updates_and_resumes_on_the_cpu(tmp_path):
    """On CUDA the updates are CUDA-graph replays that train the live networks in place (so the checkpoint holds the
    trained ones), and the checkpoint of the CUDA run loads into a CPU trainer."""
    config = TrainerConfig(total_frames=120, steps_per_batch=10, warmup_frames=20, eval_interval=60)
    trainer = _stacked_sac_trainer(tmp_path, runs=2, config=config, device="cuda:0")
    initial = {name: value.clone() for name, value in trainer.agents[0].updater.loss.state_dict().items()}
    summary = trainer.train()
    assert set(trainer._captured) == {"internal"} and trainer.agents[0].buffers.device.type == "cuda"
    trained = trainer.agents[0].updater.loss.state_dict()
    assert all(bool(torch.isfinite(value).all()) for value in trained.values())
    assert not any(torch.equal(trained[name], initial[name]) for name in trained if name.startswith("critic."))
    cpu = _stacked_sac_trainer(tmp_path / "cpu", runs=2, config=config)
    cpu.load_checkpoint(tmp_path / "checkpoint.pt")
    assert cpu.summary() == summary
    for name, value in cpu.agents[0].updater.loss.state_dict().items():
        assert torch.equal(value, trained[name].cpu()), name
