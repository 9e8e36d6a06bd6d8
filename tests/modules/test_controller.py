"""Tests of the hierarchical controller: option start/end rules, per-node agent routing, random phase, counters."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.controller import OPTION_KEYS, HierarchicalController

GRAPH = ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=4)


def _node_from_observation():
    """A Selector whose label is written in observation[:, 0] (so tests choose each env's node)."""

    def select(observation):
        node = observation[:, 0].long()
        return node, torch.nn.functional.one_hot(node.clamp(0, 2), 3).float()

    return TensorDictModule(select, in_keys=["observation"], out_keys=["node", "node_probs"])


def _evaluator_from_observation():
    """An Evaluator choosing the goal node written in observation[:, 1] (one-hot p on its slot)."""

    def evaluate(observation, node):
        goal = observation[:, 1].long()
        slot = GRAPH.slot_of[node, goal]
        probs = torch.nn.functional.one_hot(slot, GRAPH.max_degree).float()
        return probs, slot, goal, torch.zeros(node.shape)

    return TensorDictModule(
        evaluate,
        in_keys=["observation", "node"],
        out_keys=[("evaluator", "probs"), ("evaluator", "slot"), ("evaluator", "goal"), ("evaluator", "log_prob")],
    )


def _random_goal_evaluator():
    """An Evaluator choosing a uniformly random valid slot (to start options often in a real rollout)."""

    def evaluate(node):
        logits = torch.rand(node.shape[0], GRAPH.max_degree).masked_fill(~GRAPH.neighbour_mask[node], -1.0)
        slot = logits.argmax(-1)
        return torch.nn.functional.one_hot(slot, GRAPH.max_degree).float(), slot, GRAPH.neighbour_index[node, slot], \
            torch.zeros(node.shape)

    return TensorDictModule(evaluate, in_keys=["node"], out_keys=[("evaluator", "probs"), ("evaluator", "slot"),
                                                                  ("evaluator", "goal"), ("evaluator", "log_prob")])


def _constant_agent(value: float):
    """An internal agent whose action is a known constant, to tell which agent acted."""
    return TensorDictModule(lambda obs: torch.full((obs.shape[0], 1), value), in_keys=["observation"],
                            out_keys=["action"])


def _goal_agent(offset: float):
    """An external agent whose action is offset + goal node / 10, to check it received the option's goal."""
    return TensorDictModule(lambda goal: (offset + goal.float() / 10).unsqueeze(-1), in_keys=[("option", "goal")],
                            out_keys=["action"])


def _controller(**kwargs):
    internal = [_constant_agent(-0.5), _constant_agent(-0.25), _constant_agent(-0.75)]
    external = [_goal_agent(0.0), _goal_agent(0.5), _goal_agent(0.0)]
    return HierarchicalController(GRAPH, _node_from_observation(), _evaluator_from_observation(), internal, external,
                                  action_spec=Bounded(-1.0, 1.0, shape=(5, 1)), **kwargs)


def _batch(nodes, goals, *, active, start, option_goal, steps, is_init=None):
    n = len(nodes)
    observation = torch.zeros(n, 8)
    observation[:, 0] = torch.tensor(nodes, dtype=torch.float32)
    observation[:, 1] = torch.tensor(goals, dtype=torch.float32)
    td = TensorDict({"observation": observation}, batch_size=[n])
    td["option", "active"] = torch.tensor(active)
    td["option", "start_node"] = torch.tensor(start)
    td["option", "goal"] = torch.tensor(option_goal)
    td["option", "steps"] = torch.tensor(steps)
    td["option", "probs"] = torch.full((n, GRAPH.max_degree), 0.25)
    td["is_init"] = torch.tensor(is_init if is_init is not None else [False] * n).unsqueeze(-1)
    return td


def test_mixed_batch_routes_each_env_to_the_right_agent_and_option_rule():
    """Staying, starting, continuing, goal-reaching and episode-start envs in one batch follow
    docs/method.md#control-loop."""
    controller = _controller()
    # env0 stays in 0; env1 starts 1->2; env2 continues 1->0; env3 reached goal 2 and stays; env4 new episode, stays.
    td = _batch([0, 1, 1, 2, 1], [0, 2, 1, 2, 1], active=[False, False, True, True, True], start=[0, 1, 1, 1, 1],
                option_goal=[0, 0, 0, 2, 2], steps=[0, 0, 3, 4, 6], is_init=[False, False, False, False, True])
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td)
    torch.testing.assert_close(out["action"].squeeze(-1), torch.tensor([-0.5, 0.7, 0.5, -0.75, -0.25]))
    assert out["option", "active"].tolist() == [False, True, True, False, False]
    assert out["option", "start_node"].tolist() == [0, 1, 1, 2, 1]
    assert out["option", "goal"].tolist() == [0, 2, 0, 2, 1]
    assert out["option", "steps"].tolist() == [0, 0, 3, 0, 0]
    assert out["next", "option", "steps"].tolist() == [0, 1, 4, 0, 0]
    assert out["next", "option", "active"].tolist() == [False, True, True, False, False]
    # The continuing option keeps its initial p; the others carry the Evaluator's new choice.
    torch.testing.assert_close(out["option", "probs"][2], torch.full((3,), 0.25))
    torch.testing.assert_close(out["option", "probs"][1], torch.tensor([0.0, 0.0, 1.0]))
    assert out["evaluator", "goal"].tolist() == [0, 2, 0, 2, 1]
    assert out["evaluator", "slot"].tolist() == [0, 2, 1, 0, 0]
    counters = controller.counters()
    assert counters["node_steps"].tolist() == [1, 3, 1]
    assert counters["options_started"][1, 2] == 1 and counters["options_started"].sum() == 1
    assert counters["options_reached_goal"] == 1 and counters["options_interrupted"] == 1
    assert counters["option_length_total"] == 10
    assert counters["evaluator_choices"].sum() == 4 and counters["evaluator_choices"][1, 2] == 1


def test_option_leaving_to_another_node_ends_and_counts_as_failure():
    """An option 1->0 whose state lands in node 2 ends, queries the Evaluator and counts as left elsewhere."""
    controller = _controller()
    td = _batch([2], [2], active=[True], start=[1], option_goal=[0], steps=[2])
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td)
    assert not out["option", "active"].item() and out["action"].item() == pytest.approx(-0.75)
    assert controller.counters()["options_left_elsewhere"] == 1


def test_fixed_length_option_ends_after_its_length():
    """A fixed-length option (expert) of node 1 ends once it has run option_lengths[1] actions, even in node 1."""
    controller = _controller(option_lengths=[0, 2, 0])
    td = _batch([1, 1], [1, 1], active=[True, True], start=[1, 1], option_goal=[2, 2], steps=[1, 2])
    out = controller(td)
    assert out["option", "active"].tolist() == [True, False]
    torch.testing.assert_close(out["action"].squeeze(-1), torch.tensor([0.7, -0.25]))
    assert controller.counters()["options_timed_out"] == 1


def test_fixed_length_option_crosses_other_nodes_and_ends_at_its_goal():
    """A fixed-length option 1 -> 2 is committed: passing through node 0 on its way does not end it (a re-grasp lifts
    the fingers through "no contact"), reaching its goal node 2 before its length does, and so does its length."""
    controller = _controller(option_lengths=[0, 4, 0])
    td = _batch([0, 2, 0], [0, 2, 0], active=[True, True, True], start=[1, 1, 1], option_goal=[2, 2, 2],
                steps=[1, 2, 4])
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td)
    assert out["option", "active"].tolist() == [True, False, False]
    assert out["action"][0].item() == pytest.approx(0.7)  # still node 1's external agent, towards goal 2
    counters = controller.counters()
    assert counters["options_reached_goal"] == 1 and counters["options_left_elsewhere"] == 1


def test_expert_option_length_and_carried_direction():
    """An expert external agent sets its node's option length and its direction is carried under ("next", "option")."""
    from cgraph_trl.modules.expert import ExpertTrajectoryAgent

    table = torch.tensor([0.1, 0.2, 0.3, 0.4]).reshape(1, 2, 2, 1).expand(3, 2, 2, 1)
    expert = ExpertTrajectoryAgent(table, hold=1, direction_fn=lambda obs: (obs[:, 2] > 0).long())
    internal = [_constant_agent(-0.5), _constant_agent(-0.25), _constant_agent(-0.75)]
    controller = HierarchicalController(GRAPH, _node_from_observation(), _evaluator_from_observation(), internal,
                                        [_goal_agent(0.0), expert, _goal_agent(0.0)],
                                        action_spec=Bounded(-1.0, 1.0, shape=(1,)))
    assert controller.option_lengths.tolist() == [0, 2, 0]
    assert ("next", "option", "direction") in controller.out_keys
    assert ("option", "direction") in controller.make_primer().primers.keys(True, True)
    # env0 starts 1 -> 2 with direction 1 (waypoint 0); env1 is at step 1 of its option (waypoint 1, direction 0).
    td = _batch([1, 1], [2, 1], active=[False, True], start=[1, 1], option_goal=[1, 0], steps=[0, 1])
    td["observation"][0, 2] = 1.0
    td["option", "direction"] = torch.tensor([0, 0])
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td)
    torch.testing.assert_close(out["action"].squeeze(-1), torch.tensor([0.3, 0.2]))
    assert out["next", "option", "direction"].tolist() == [1, 0]


def test_per_node_agent_assignment_runs_each_distinct_module_once_per_call():
    """One module shared by nodes 0 and 2 and another for node 1 act where their nodes are, each called once."""
    calls = []

    def tagged(value):
        def act(obs):
            calls.append(value)
            return torch.full((obs.shape[0], 1), value)

        return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])

    shared, qp_like = tagged(0.1), tagged(0.9)
    controller = HierarchicalController(
        GRAPH, _node_from_observation(), _evaluator_from_observation(), [shared, qp_like, shared],
        [_goal_agent(0.0)] * 3, action_spec=Bounded(-1.0, 1.0, shape=(1,)))
    td = _batch([0, 1, 2, 1], [0, 1, 2, 1], active=[False] * 4, start=[0] * 4, option_goal=[0] * 4, steps=[0] * 4)
    out = controller(td)
    torch.testing.assert_close(out["action"].squeeze(-1), torch.tensor([0.1, 0.9, 0.1, 0.9]))
    assert sorted(calls) == [0.1, 0.9]


def test_random_phase_is_uniform_with_random_evaluator_and_off_in_deterministic_mode():
    """The warm-up draws uniform actions and p = softmax(N(0, I)) on valid slots; deterministic mode ignores it."""
    torch.manual_seed(0)
    controller = _controller()
    controller.random_phase = True
    n = 4000
    td = _batch([0] * n, [0] * n, active=[False] * n, start=[0] * n, option_goal=[0] * n, steps=[0] * n)
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td.clone())
    action = out["action"]
    assert action.min() >= -1 and action.max() <= 1 and abs(action.mean().item()) < 0.05
    probs = out["evaluator", "probs"]
    assert (probs[:, 2] == 0).all(), "padding slot of node 0 must get zero probability"
    torch.testing.assert_close(probs.sum(-1), torch.ones(n))
    # Node 0 has two valid slots: about half the random Evaluator draws move to node 1.
    assert 0.45 < out["option", "active"].float().mean().item() < 0.55
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = controller(td.clone())
    assert (out["action"] == -0.5).all() and not out["option", "active"].any()


def test_a_warmup_policy_replaces_the_uniform_actions_and_only_its_action_reaches_the_step():
    """With a warm-up policy the random phase plays its actions (the Evaluator stays random); its other outputs stay
    out of the step, and outside the random phase, or when acting deterministically, it is not called."""
    calls = []

    def demonstrate(observation):
        calls.append(len(observation))
        return observation[:, 2:3] - 0.3, torch.ones(len(observation))

    demonstrator = TensorDictModule(demonstrate, in_keys=["observation"], out_keys=["action", ("script", "phase")])
    controller = _controller(warmup_policy=demonstrator)
    controller.random_phase = True
    td = _batch([0, 1, 2], [0, 1, 2], active=[False] * 3, start=[0, 1, 2], option_goal=[0, 1, 2], steps=[0] * 3)
    td["observation"][:, 2] = torch.tensor([0.1, 0.2, 0.9])
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td.clone())
    torch.testing.assert_close(out["action"].squeeze(-1), torch.tensor([-0.2, -0.1, 0.6]))
    assert ("script", "phase") not in out.keys(True) and calls == [3]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = controller(td.clone())
    assert (out["action"].squeeze(-1) == torch.tensor([-0.5, -0.25, -0.75])).all() and calls == [3]
    controller.random_phase = False
    with set_exploration_type(ExplorationType.RANDOM):
        controller(td.clone())
    assert calls == [3]


def test_warmup_agents_keeps_the_agents_actions_with_a_random_evaluator():
    """With warmup_agents the random phase's Evaluator is random (about half of node 0's draws start the option to
    node 1) while the agents act: the internal agent where the env stays, the option's external agent where one
    starts; it cannot be combined with a warm-up policy."""
    torch.manual_seed(0)
    controller = _controller(warmup_agents=True)
    controller.random_phase = True
    n = 2000
    td = _batch([0] * n, [0] * n, active=[False] * n, start=[0] * n, option_goal=[0] * n, steps=[0] * n)
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td.clone())
    started = out["option", "active"]
    assert 0.45 < started.float().mean().item() < 0.55
    expected = torch.where(started, 0.1, -0.5)  # node 0's external agent toward node 1: 0 + 1/10
    torch.testing.assert_close(out["action"].squeeze(-1), expected)
    with pytest.raises(ValueError, match="excludes a warmup_policy"):
        _controller(warmup_agents=True, warmup_policy=_constant_agent(0.3))


def test_a_warmup_evaluator_chooses_in_its_share_of_the_environments_and_the_agents_act():
    """A warm-up Evaluator (a rule: stay in node 0) makes the random phase's choices in the first quarter of the
    environments, by index; the rest keep the random Evaluator (about half start the option to node 1); the agents
    act in both, and outside the random phase the learned Evaluator chooses again."""
    torch.manual_seed(0)
    n = 2000
    controller = _controller(warmup_evaluator=_evaluator_from_observation(), warmup_evaluator_share=0.25)
    assert controller.warmup_agents  # implied: the trainer stores the rule's transitions
    controller.random_phase = True
    td = _batch([0] * n, [0] * n, active=[False] * n, start=[0] * n, option_goal=[0] * n, steps=[0] * n)
    with set_exploration_type(ExplorationType.RANDOM):
        out = controller(td.clone())
    started = out["option", "active"]
    assert not started[: n // 4].any() and (out["evaluator", "slot"][: n // 4] == 0).all()
    assert 0.45 < started[n // 4:].float().mean().item() < 0.55
    torch.testing.assert_close(out["action"].squeeze(-1), torch.where(started, 0.1, -0.5))
    controller.random_phase = False
    td["observation"][:, 1] = 1.0  # the learned Evaluator (this test's: the goal in the observation) moves to 1
    with set_exploration_type(ExplorationType.RANDOM):
        assert controller(td.clone())["option", "active"].all()
    with pytest.raises(ValueError, match="excludes a warmup_policy"):
        _controller(warmup_evaluator=_evaluator_from_observation(), warmup_policy=_constant_agent(0.3))
    with pytest.raises(ValueError, match=r"warmup_evaluator_share must lie in \[0, 1\], got 1.5"):
        _controller(warmup_evaluator=_evaluator_from_observation(), warmup_evaluator_share=1.5)


def test_primer_declares_option_keys_and_spec_covers_every_output():
    """make_primer holds the five option keys; the collector spec lists every key the controller writes."""
    controller = _controller()
    primer = controller.make_primer()
    assert set(primer.primers.keys(True, True)) == set(OPTION_KEYS)
    td = controller(_batch([1], [2], active=[False], start=[1], option_goal=[1], steps=[0]))
    assert set(controller.spec.keys(True, True)) <= set(td.keys(True, True))
    assert set(controller.out_keys) == set(controller.spec.keys(True, True))


def test_rejects_bad_configuration_and_bad_selector_output():
    """Missing agents and out-of-range nodes raise a clear ValueError."""
    with pytest.raises(ValueError, match="external agent"):
        HierarchicalController(GRAPH, _node_from_observation(), _evaluator_from_observation(),
                               [_constant_agent(0.0)] * 3, [None] * 3, action_spec=Bounded(-1.0, 1.0, shape=(1,)))
    controller = _controller()
    with pytest.raises(ValueError, match="Selector"):
        controller(_batch([5], [0], active=[False], start=[0], option_goal=[0], steps=[0]))


def test_collector_carries_the_option_state_with_a_real_env():
    """With the primer, a torchrl Collector on CartStemContactEnv carries ("next", "option") to the next step."""
    from cgraph_envs import CartStemContactEnv
    from cgraph_envs.cart_stem_contact.mdp import config_rule
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from cgraph_trl.modules.selector import RuleSelector

    with warnings.catch_warnings():  # torchrl 0.15 deprecates its own class on first import (see cgraph_trl.trainer)
        warnings.simplefilter("ignore", DeprecationWarning)
        from torchrl.collectors import Collector

    torch.manual_seed(0)
    base = CartStemContactEnv(4, seed=0, max_episode_steps=6)
    internal = [_constant_agent(0.0)] * 3
    external = [_goal_agent(0.0), _goal_agent(0.5), _goal_agent(0.0)]
    selector = RuleSelector(config_rule, in_keys=["observation"], num_nodes=3)
    controller = HierarchicalController(GRAPH, selector, _random_goal_evaluator(), internal, external,
                                        action_spec=base.action_spec)
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer()))
    collector = Collector(env, controller, frames_per_batch=4 * 12, total_frames=4 * 12)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (4, 12)
    now, after = batch[:, :-1], batch[:, 1:]
    same_episode = ~now["next", "done"].squeeze(-1)
    continued = same_episode & after["option", "active"] & now["option", "active"] & (
        after["option", "steps"] > 0)
    assert continued.any(), "some option must run for several steps"
    # The option that runs at t + 1 is the one advanced at t: same start and goal, one more step.
    for key in ("start_node", "goal"):
        assert torch.equal(after["option", key][continued], now["next", "option", key][continued])
    assert torch.equal(after["option", "steps"][continued], now["option", "steps"][continued] + 1)
    # After an episode end the new episode starts with no option carried over (is_init resets it).
    restarted = now["next", "done"].squeeze(-1)
    assert restarted.any()
    assert (after["is_init"].squeeze(-1)[restarted]).all()
    assert (after["option", "steps"][restarted] == 0).all()
