"""TransitionRouter: internal, Evaluator (option) and external (HER) transitions on hand-built CartStemContact steps."""

from __future__ import annotations

import random

import pytest
import torch
from tensordict import TensorDict

from cgraph_trl.data import TransitionRouter
from cgraph_trl.graph import ConfigurationGraph

NEIGHBOURS = [[0, 1], [0, 1, 2], [1, 2]]  # slots: node 0 (0, 1), node 1 (1, 0, 2), node 2 (2, 1)
OBS_DIM = 8


def make_graph(mode: str = "paper") -> ConfigurationGraph:
    torch.manual_seed(0)
    return ConfigurationGraph(NEIGHBOURS, identifier_dim=4, goal_code_mode=mode)


def obs(value: float) -> torch.Tensor:
    """A recognisable observation: every entry = value."""
    return torch.full((OBS_DIM,), float(value))


def make_step(*, s, a, i, j, r, s_next=None, p=None, active=None, goal=None, start=None, steps=None,
              terminated=None, done=None, store=True) -> TensorDict:
    """One collected step of len(i) envs; per-env lists, option off and no episode end unless given."""
    n = len(i)
    i_t = torch.tensor(i)
    fields = {
        "observation": torch.stack([obs(v) for v in s]),
        "action": torch.tensor(a, dtype=torch.float32).reshape(n, 1),
        "node": i_t,
        ("evaluator", "probs"): torch.tensor(p, dtype=torch.float32) if p is not None else torch.zeros(n, 3),
        ("option", "active"): torch.tensor(active if active is not None else [False] * n),
        ("option", "goal"): torch.tensor(goal) if goal is not None else i_t.clone(),
        ("option", "start_node"): torch.tensor(start) if start is not None else i_t.clone(),
        ("option", "steps"): torch.tensor(steps) if steps is not None else torch.zeros(n, dtype=torch.long),
        ("next", "observation"): torch.stack([obs(v) for v in (s_next if s_next is not None else [x + 1 for x in s])]),
        ("next", "node"): torch.tensor(j),
        ("next", "reward"): torch.tensor(r, dtype=torch.float32).reshape(n, 1),
        ("next", "terminated"): torch.tensor(terminated if terminated is not None else [False] * n).reshape(n, 1),
        ("next", "done"): torch.tensor(done if done is not None else [False] * n).reshape(n, 1),
        "store_evaluator": torch.tensor(store if isinstance(store, list) else [store] * n),
    }
    return TensorDict(fields, batch_size=[n])


def close(x: torch.Tensor, expected) -> None:
    """x equals the nested list expected (float tolerance)."""
    torch.testing.assert_close(x, torch.tensor(expected, dtype=x.dtype))


def first_values(x: torch.Tensor) -> list[float]:
    """The recognisable value of each observation (entry 0), rounded."""
    return [round(v, 5) for v in x[:, 0].tolist()]


def test_internal_every_step_with_real_done():
    """Every step of every env goes to node i's internal buffer, with done = terminated (time-outs not terminal)."""
    router = TransitionRouter(make_graph(), 2, obs_dim=OBS_DIM, action_dim=1)
    out = router(make_step(s=[1, 10], a=[0.1, -0.2], i=[1, 0], j=[2, 0], r=[-0.5, -0.25],
                           active=[True, False], goal=[2, 0], start=[1, 0], terminated=[False, True],
                           done=[True, True]))
    internal = out.internal
    assert internal.batch_size == torch.Size([2])
    assert first_values(internal["observation"]) == [1.0, 10.0]
    assert first_values(internal["next", "observation"]) == [2.0, 11.0]
    assert internal["action"].squeeze(-1).tolist() == pytest.approx([0.1, -0.2])
    assert internal["reward"].squeeze(-1).tolist() == [-0.5, -0.25]
    assert internal["next", "done"].squeeze(-1).tolist() == [False, True]  # env 0 timed out: not terminal
    assert internal["node"].tolist() == [1, 0] and internal["next", "node"].tolist() == [2, 0]
    assert router.counters()["internal_transitions"].tolist() == [1, 1, 0]


@pytest.mark.parametrize(("mode", "expected"), [("replace", -1.0), ("add", -1.5), ("none", -0.5)])
def test_boundary_penalty(mode, expected):
    """A one-step Evaluator transition whose node changed gets the penalty (replaced/added/none); others keep r."""
    router = TransitionRouter(make_graph(), 2, obs_dim=OBS_DIM, action_dim=1, penalty=-1.0, penalty_mode=mode)
    p = [[0.7, 0.2, 0.1], [0.6, 0.4, 0.0]]
    ev = router(make_step(s=[1, 5], a=[0.0, 0.0], i=[1, 1], j=[1, 0], r=[-0.5, -0.5], p=p)).evaluator
    assert ev["reward"].squeeze(-1).tolist() == [-0.5, expected]
    close(ev["action"], p)
    assert ev["discount_exponent"].squeeze(-1).tolist() == [1.0, 1.0]
    assert ev["node"].tolist() == [1, 1] and ev["next", "node"].tolist() == [1, 0]


def run_option(router, *, smdp_check=None):
    """Env 0: an option 1 -> 2 over three steps (node change at the third); env 1 stays in node 0 meanwhile."""
    p_opt, p_later = [0.1, 0.2, 0.7], [0.3, 0.3, 0.4]
    rewards = [-0.5, -0.4, -0.3]
    outs = []
    for t in range(3):
        outs.append(router(make_step(
            s=[1 + t, 20 + t], a=[0.0, 0.0], i=[1, 0], j=[1 if t < 2 else 2, 0], r=[rewards[t], -0.1],
            p=[p_opt if t == 0 else p_later, [0.9, 0.1, 0.0]], active=[True, False], goal=[2, 0], start=[1, 0],
            steps=[t, 0])))
    return outs, p_opt


def test_option_sums_every_k():
    """An option that reaches another node stores (s_k, p_opt, sum_{t'>=k} r, s_end) for every k, gamma^1."""
    router = TransitionRouter(make_graph(), 2, obs_dim=OBS_DIM, action_dim=1)
    outs, p_opt = run_option(router)
    # Steps 0 and 1: only env 1's one-step transitions (no option transition before the end).
    for t in range(2):
        assert outs[t].evaluator["node"].tolist() == [0]
        assert first_values(outs[t].evaluator["observation"]) == [20.0 + t]
    ev = outs[2].evaluator
    option = ev[ev["node"] == 1]
    assert first_values(option["observation"]) == [1.0, 2.0, 3.0]
    assert option["reward"].squeeze(-1).tolist() == pytest.approx([-1.2, -0.7, -0.3], abs=1e-6)
    close(option["action"], [p_opt] * 3)
    assert first_values(option["next", "observation"]) == [4.0, 4.0, 4.0]
    assert option["next", "node"].tolist() == [2, 2, 2]
    assert option["next", "done"].squeeze(-1).tolist() == [False] * 3
    assert option["discount_exponent"].squeeze(-1).tolist() == [1.0, 1.0, 1.0]
    counters = router.counters()
    assert counters["options_ended"].tolist() == [0, 1, 0]
    assert counters["options_succeeded"].tolist() == [0, 1, 0]
    assert counters["option_steps"].tolist() == [0, 3, 0]
    assert counters["evaluator_transitions"].tolist() == [3, 3, 0]


def test_option_sums_smdp():
    """With option_discount='smdp', R_k = sum gamma^(t'-k) r_t' and the exponent is T - k."""
    gamma = 0.9
    router = TransitionRouter(make_graph(), 2, obs_dim=OBS_DIM, action_dim=1, option_discount="smdp", gamma=gamma)
    outs, _ = run_option(router)
    option = outs[2].evaluator[outs[2].evaluator["node"] == 1]
    expected = [-0.5 + gamma * -0.4 + gamma**2 * -0.3, -0.4 + gamma * -0.3, -0.3]
    assert option["reward"].squeeze(-1).tolist() == pytest.approx(expected, abs=1e-6)
    assert option["discount_exponent"].squeeze(-1).tolist() == [3.0, 2.0, 1.0]


def test_option_flushed_at_episode_end_and_cleared():
    """An option still running at an episode end (time-out) is flushed with j = i, not terminal, then cleared."""
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1)
    common = dict(a=[0.0], i=[0], j=[0], p=[[0.2, 0.8, 0.0]], active=[True], goal=[1], start=[0])
    router(make_step(s=[1], r=[-1.0], steps=[0], **common))
    ev = router(make_step(s=[2], r=[-0.5], steps=[1], done=[True], **common)).evaluator
    assert ev["reward"].squeeze(-1).tolist() == [-1.5, -0.5]
    assert ev["next", "done"].squeeze(-1).tolist() == [False, False]
    assert ev["next", "node"].tolist() == [0, 0]
    assert router.counters()["options_succeeded"].tolist() == [0, 0, 0]
    # Next episode: a fresh option starts with an empty record.
    router(make_step(s=[7], r=[-0.1], steps=[0], **common))
    ev = router(make_step(s=[8], a=[0.0], i=[0], j=[1], r=[-0.2], p=[[0.5, 0.5, 0.0]], active=[True], goal=[1],
                          start=[0], steps=[1], terminated=[True], done=[True])).evaluator
    assert first_values(ev["observation"]) == [7.0, 8.0]
    assert ev["reward"].squeeze(-1).tolist() == pytest.approx([-0.3, -0.2])
    close(ev["action"], [[0.2, 0.8, 0.0]] * 2)
    assert ev["next", "done"].squeeze(-1).tolist() == [True, True]


def test_option_stopped_by_controller_is_closed_next_step():
    """A fixed-length option the controller stops without a node change is closed at the next step from s_{t+1}."""
    router = TransitionRouter(make_graph(), 2, obs_dim=OBS_DIM, action_dim=1)
    p = [[0.2, 0.8, 0.0], [0.1, 0.0, 0.9]]
    for t in range(2):
        out = router(make_step(s=[1 + t, 11 + t], a=[0.0, 0.0], i=[0, 1], j=[0, 1], r=[-0.5, -0.25], p=p,
                               active=[True, True], goal=[1, 2], start=[0, 1], steps=[t, t]))
        assert out.evaluator.batch_size == torch.Size([0])
    # Env 0: the option is over (inactive step); env 1: a new option starts at once (steps = 0).
    ev = router(make_step(s=[3, 13], a=[0.0, 0.0], i=[0, 1], j=[0, 1], r=[-2.0, -3.0], p=[[1.0, 0.0, 0.0],
                          [0.0, 1.0, 0.0]], active=[False, True], goal=[0, 0], start=[0, 1], steps=[0, 0])).evaluator
    stay = ev[:1]
    assert first_values(stay["observation"]) == [3.0] and stay["reward"].item() == -2.0
    closed = ev[1:]
    assert closed["node"].tolist() == [0, 0, 1, 1]
    assert first_values(closed["observation"]) == [1.0, 2.0, 11.0, 12.0]
    assert closed["reward"].squeeze(-1).tolist() == [-1.0, -0.5, -0.5, -0.25]
    assert first_values(closed["next", "observation"]) == [3.0, 3.0, 13.0, 13.0]
    assert closed["next", "node"].tolist() == [0, 0, 1, 1]
    assert closed["next", "done"].squeeze(-1).tolist() == [False] * 4
    close(closed["action"], [p[0], p[0], p[1], p[1]])
    counters = router.counters()
    assert counters["options_ended"].tolist() == [1, 1, 0] and counters["options_succeeded"].tolist() == [0, 0, 0]


def test_fixed_length_option_is_closed_at_its_goal_not_at_a_node_change():
    """With option_lengths, an option of node 1 (1 -> 2) that passes through node 0 stays open; it closes, with all
    its k, when it reaches node 2. Without option_lengths the same steps close it at the first change (into 0)."""
    p = [[0.0, 0.0, 1.0]]
    steps = [dict(s=[1], a=[0.1], i=[1], j=[0], r=[-1.0], steps=[0]),
             dict(s=[2], a=[0.2], i=[0], j=[0], r=[-2.0], steps=[1]),
             dict(s=[3], a=[0.3], i=[0], j=[2], r=[-3.0], steps=[2])]

    def closed(router):
        return [router(make_step(**step, p=p, active=[True], goal=[2], start=[1])).evaluator.shape[0]
                for step in steps]

    committed = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1, option_lengths=[0, 4, 0])
    assert closed(committed) == [0, 0, 3]  # one transition per k = 0, 1, 2 at the goal
    assert closed(TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1))[0] == 1
    with pytest.raises(ValueError, match="option_lengths needs 3"):
        TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1, option_lengths=[4])


def test_store_evaluator_false_stores_no_evaluator_transition():
    """During the warm-up (store_evaluator False) no Evaluator transition is stored, options still end and clear."""
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1)
    out = router(make_step(s=[1], a=[0.0], i=[1], j=[0], r=[-1.0], active=[True], goal=[0], start=[1], store=False))
    assert out.evaluator.batch_size == torch.Size([0])
    assert router.counters()["options_ended"].tolist() == [0, 1, 0]
    out = router(make_step(s=[2], a=[0.0], i=[0], j=[0], r=[-1.0], store=True))
    assert out.evaluator.batch_size == torch.Size([1])  # the one-step transition only: the option record is empty


def segment(router, values, nodes, next_node, *, done_last=False):
    """Feeds one env a segment in nodes[...] whose last step goes to next_node; returns the last call's output."""
    for t, v in enumerate(values):
        last = t == len(values) - 1
        out = router(make_step(s=[v], a=[0.1 * v], i=[nodes[t]], j=[next_node if last else nodes[t]], r=[-0.5],
                               done=[done_last and last]))
        if not last:
            assert out.external.batch_size == torch.Size([0])
    return out


@pytest.mark.parametrize("mode", ["paper", "one_hot"])
def test_her_relabelling_from_node_1_to_2(mode):
    """Leaving node 1 for 2: goal 2 ends +20 done, goal 0 ends -2 done, earlier steps -1 not done; codes appended."""
    graph = make_graph(mode)
    router = TransitionRouter(graph, 1, obs_dim=OBS_DIM, action_dim=1)
    ext = segment(router, [1, 2, 3], [1, 1, 1], 2).external
    # Order: candidate goals in slot order (node 1: slot 1 = node 0, slot 2 = node 2), then steps.
    assert ext["goal"].tolist() == [0, 0, 0, 2, 2, 2]
    assert ext["node"].tolist() == [1] * 6
    assert ext["reward"].squeeze(-1).tolist() == [-1.0, -1.0, -2.0, -1.0, -1.0, 20.0]
    assert ext["next", "done"].squeeze(-1).tolist() == [False, False, True, False, False, True]
    assert ext["next", "node"].tolist() == [1, 1, 2, 1, 1, 2]
    assert ext["action"].squeeze(-1).tolist() == pytest.approx([0.1, 0.2, 0.3] * 2)
    assert first_values(ext["observation"]) == [1.0, 2.0, 3.0] * 2
    assert first_values(ext["next", "observation"]) == [2.0, 3.0, 4.0] * 2
    if mode == "paper":
        code_0, code_2 = graph.identifiers.detach()[0], graph.identifiers.detach()[2]
    else:
        code_0, code_2 = torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    codes = torch.stack([code_0] * 3 + [code_2] * 3)
    assert ext["observation"].shape == (6, OBS_DIM + codes.shape[-1])
    torch.testing.assert_close(ext["observation"][:, OBS_DIM:], codes)
    torch.testing.assert_close(ext["next", "observation"][:, OBS_DIM:], codes)
    assert not ext["observation"].requires_grad
    assert router.counters()["external_transitions"].tolist() == [0, 6, 0]


def test_her_positive_only_from_node_0_and_jump_dropped():
    """Node 0 -> 1 stores only goal-1 positives; a 0 -> 2 jump (not a neighbour) is dropped and its segment cleared."""
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1)
    ext = segment(router, [1, 2], [0, 0], 1).external
    assert ext["goal"].tolist() == [1, 1]
    assert ext["reward"].squeeze(-1).tolist() == [-1.0, 20.0]
    assert ext["next", "done"].squeeze(-1).tolist() == [False, True]
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1)
    assert segment(router, [1, 2], [0, 0], 2).external.batch_size == torch.Size([0])
    assert router.counters()["segments_dropped"].tolist() == [1, 0, 0]
    ext = segment(router, [5], [0], 1).external  # the next segment starts empty
    assert first_values(ext["observation"]) == [5.0]


@pytest.mark.parametrize("flush", [False, True])
def test_episode_end_segment_flush(flush):
    """At an episode end without a node change the segment is stored only with the flush: all R_step, no terminal."""
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1, flush_segment_at_episode_end=flush)
    ext = segment(router, [1, 2], [1, 1], 1, done_last=True).external
    if not flush:
        assert ext.batch_size == torch.Size([0])
    else:
        assert ext["goal"].tolist() == [0, 0, 2, 2]
        assert ext["reward"].squeeze(-1).tolist() == [-1.0] * 4
        assert ext["next", "done"].squeeze(-1).tolist() == [False] * 4
    ext = segment(router, [9], [1], 2).external  # reset: the next episode's segment holds only its own step
    assert first_values(ext["observation"]) == [9.0, 9.0]


def test_envs_in_different_phases():
    """One batch: env 0 leaves node 1 in an option, env 1 starts an option, env 2 stays, env 3 times out."""
    router = TransitionRouter(make_graph(), 4, obs_dim=OBS_DIM, action_dim=1)
    p = [[0.1, 0.1, 0.8], [0.1, 0.9, 0.0], [1.0, 0.0, 0.0], [0.3, 0.7, 0.0]]
    router(make_step(s=[1, 11, 21, 31], a=[0] * 4, i=[1, 2, 2, 0], j=[1, 2, 2, 0], r=[-1.0] * 4, p=p,
                     active=[True, False, False, False], goal=[2, 2, 2, 0], start=[1, 2, 2, 0]))
    out = router(make_step(s=[2, 12, 22, 32], a=[0] * 4, i=[1, 2, 2, 0], j=[2, 2, 1, 0], r=[-0.5] * 4, p=p,
                           active=[True, True, False, False], goal=[2, 1, 2, 0], start=[1, 2, 2, 0], steps=[1, 0, 0, 0],
                           done=[False, False, False, True]))
    ev = out.evaluator
    # One-step: env 2 (crossed 2 -> 1: penalty) and env 3 (time-out: not terminal); then env 0's two option steps.
    assert first_values(ev["observation"]) == [22.0, 32.0, 1.0, 2.0]
    assert ev["reward"].squeeze(-1).tolist() == [-1.0, -0.5, -1.5, -0.5]
    assert ev["next", "done"].squeeze(-1).tolist() == [False] * 4
    assert ev["node"].tolist() == [2, 0, 1, 1]
    ext = out.external
    # env 0 leaves 1 -> 2 after 2 steps (goals 0 and 2); env 2 leaves 2 -> 1 after 2 steps (goal 1 only).
    assert ext["node"].tolist() == [1, 1, 1, 1, 2, 2]
    assert ext["goal"].tolist() == [0, 0, 2, 2, 1, 1]
    assert ext["reward"].squeeze(-1).tolist() == [-1.0, -2.0, -1.0, 20.0, -1.0, 20.0]
    assert first_values(ext["observation"]) == [1.0, 2.0, 1.0, 2.0, 21.0, 22.0]
    # env 1's option keeps running: it is closed two steps later with both of its steps.
    out = router(make_step(s=[3, 13, 23, 41], a=[0] * 4, i=[2, 2, 1, 0], j=[2, 1, 1, 0], r=[-0.25] * 4, p=p,
                           active=[False, True, False, False], goal=[2, 1, 1, 0], start=[2, 2, 1, 0],
                           steps=[0, 1, 0, 0]))
    option = out.evaluator[out.evaluator["node"] == 2]
    option = option[option["next", "node"] == 1]
    assert first_values(option["observation"]) == [12.0, 13.0]
    assert option["reward"].squeeze(-1).tolist() == [-0.75, -0.25]
    assert router.counters()["options_succeeded"].tolist() == [0, 1, 1]


def test_state_dict_round_trip_mid_episode():
    """A router restored from state_dict mid-option and mid-segment emits the same transitions as the original."""
    graph = make_graph()
    router = TransitionRouter(graph, 1, obs_dim=OBS_DIM, action_dim=1)
    router(make_step(s=[1], a=[0.0], i=[1], j=[1], r=[-0.5], p=[[0.1, 0.2, 0.7]], active=[True], goal=[2],
                     start=[1]))
    restored = TransitionRouter(graph, 1, obs_dim=OBS_DIM, action_dim=1)
    restored.load_state_dict(router.state_dict())
    last = make_step(s=[2], a=[0.0], i=[1], j=[2], r=[-0.25], p=[[0.1, 0.2, 0.7]], active=[True], goal=[2],
                     start=[1], steps=[1])
    a, b = router(last.clone()), restored(last.clone())
    for kind in ("internal", "evaluator", "external"):
        assert (getattr(a, kind) == getattr(b, kind)).all()
    assert b.evaluator.batch_size == torch.Size([2]) and b.external.batch_size == torch.Size([4])
    with pytest.raises(ValueError, match="missing"):
        restored.load_state_dict({})


def test_bad_input_is_rejected():
    """Wrong shapes, out-of-range nodes and episodes longer than max_episode_steps raise ValueError."""
    router = TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1, max_episode_steps=2)
    step = make_step(s=[1], a=[0.0], i=[1], j=[1], r=[-0.5])
    with pytest.raises(ValueError, match="observation"):
        TransitionRouter(make_graph(), 1, obs_dim=7, action_dim=1)(step)
    bad = step.clone()
    bad["node"] = torch.tensor([5])
    with pytest.raises(ValueError, match="must lie in"):
        router(bad)
    router(step)
    router(step)
    with pytest.raises(ValueError, match="max_episode_steps"):
        router(step)
    with pytest.raises(ValueError, match="penalty_mode"):
        TransitionRouter(make_graph(), 1, obs_dim=OBS_DIM, action_dim=1, penalty_mode="multiply")


# ---------------------------------------------------------------------- batched vs a per-env loop reference
class LoopReference:
    """A per-environment Python transcription of docs/method.md#control-loop steps 7-12 (and the router's late option
    close)."""

    def __init__(self, graph, num_envs, penalty=-1.0, her=(-1.0, 20.0, -2.0)):
        self.graph, self.penalty, self.her = graph, penalty, her
        self.segment = [[] for _ in range(num_envs)]
        self.option = [None for _ in range(num_envs)]  # dict(states, rewards, p, start, goal)

    def close(self, e, s_end, j, d, store, out):
        opt = self.option[e]
        if store:
            for s_k, r_k in zip(opt["states"], opt["rewards"], strict=True):
                out.append((s_k, tuple(opt["p"]), round(r_k, 4), s_end, d, opt["start"], j))
        self.option[e] = None

    def step(self, td):
        evaluator, external = [], []
        for e in range(td.batch_size[0]):
            s, s_next = float(td["observation"][e, 0]), float(td["next", "observation"][e, 0])
            a = float(td["action"][e, 0])
            i, j = int(td["node"][e]), int(td["next", "node"][e])
            r = float(td["next", "reward"][e, 0])
            d, done = bool(td["next", "terminated"][e, 0]), bool(td["next", "done"][e, 0])
            active, steps = bool(td["option", "active"][e]), int(td["option", "steps"][e])
            store = bool(td["store_evaluator"][e])
            p = [round(x, 4) for x in td["evaluator", "probs"][e].tolist()]
            if self.option[e] is not None and (not active or steps == 0):
                self.close(e, s, i, False, store, evaluator)
            if active:
                if self.option[e] is None:
                    self.option[e] = {"states": [], "rewards": [], "p": p, "start": int(td["option", "start_node"][e]),
                                      "goal": int(td["option", "goal"][e])}
                self.option[e]["states"].append(s)
                self.option[e]["rewards"].append(0.0)
                self.option[e]["rewards"] = [x + r for x in self.option[e]["rewards"]]
                if j != self.option[e]["start"] or done:
                    self.close(e, s_next, j, d, store, evaluator)
            elif store:
                evaluator.append((s, tuple(p), round(self.penalty if j != i else r, 4), s_next, d, i, j))
            self.segment[e].append((s, a, s_next))
            if j != i or done:
                hood = self.graph.neighbours_of(i)
                if j != i and j in hood:
                    for g in hood[1:]:
                        for k, (s_k, a_k, s2_k) in enumerate(self.segment[e]):
                            last = k == len(self.segment[e]) - 1
                            reward = (self.her[1] if g == j else self.her[2]) if last else self.her[0]
                            external.append((s_k, round(a_k, 4), reward, s2_k, last, i, g))
                self.segment[e] = []
            if done:
                self.option[e] = None
        return sorted(evaluator), sorted(external)


def as_rows(td, kind):
    if kind == "evaluator":
        return sorted(zip(first_values(td["observation"]), [tuple(round(x, 4) for x in row) for row in
                      td["action"].tolist()], [round(x, 4) for x in td["reward"].squeeze(-1).tolist()],
                      first_values(td["next", "observation"]), td["next", "done"].squeeze(-1).tolist(),
                      td["node"].tolist(), td["next", "node"].tolist(), strict=True))
    return sorted(zip(first_values(td["observation"]), [round(x, 4) for x in td["action"].squeeze(-1).tolist()],
                      td["reward"].squeeze(-1).tolist(), first_values(td["next", "observation"]),
                      td["next", "done"].squeeze(-1).tolist(), td["node"].tolist(), td["goal"].tolist(), strict=True))


def test_batched_router_matches_per_env_loop_reference():
    """On random multi-env trajectories (options, stops, node changes, jumps, ends) the router matches a loop."""
    rng = random.Random(3)
    graph = make_graph("one_hot")
    n, horizon = 5, 10
    router = TransitionRouter(graph, n, obs_dim=OBS_DIM, action_dim=1, max_episode_steps=horizon)
    reference = LoopReference(graph, n)
    node = [rng.randrange(3) for _ in range(n)]
    t_ep = [0] * n
    option = [None] * n  # (start, goal, steps)
    counter = 0
    for t in range(120):
        s, a, j, r, active, goal, start, steps, term, done, p = [], [], [], [], [], [], [], [], [], [], []
        for e in range(n):
            counter += 1
            if option[e] is not None and (node[e] != option[e][0] or option[e][2] >= 3):
                option[e] = None  # the controller ends an option on a node change or after 3 steps
            if option[e] is None and rng.random() < 0.3:
                option[e] = (node[e], rng.choice(graph.neighbours_of(node[e])), 0)
            nxt = node[e] if rng.random() < 0.7 else rng.randrange(3)
            t_ep[e] += 1
            terminated = rng.random() < 0.05
            s.append(counter)
            a.append(round(rng.uniform(-1, 1), 3))
            j.append(nxt)
            r.append(round(rng.uniform(-1, 0), 3))
            active.append(option[e] is not None)
            start.append(option[e][0] if option[e] else node[e])
            goal.append(option[e][1] if option[e] else node[e])
            steps.append(option[e][2] if option[e] else 0)
            term.append(terminated)
            done.append(terminated or t_ep[e] == horizon)
            p.append([round(rng.random(), 3) for _ in range(3)])
            if option[e] is not None:
                option[e] = (option[e][0], option[e][1], option[e][2] + 1)
        store = [t > 10 and rng.random() < 0.9 for _ in range(n)]
        step = make_step(s=s, a=a, i=node, j=j, r=r, p=p, active=active, goal=goal, start=start, steps=steps,
                         s_next=[v + 0.5 for v in s], terminated=term, done=done, store=store)
        out = router(step)
        ref_evaluator, ref_external = reference.step(step)
        assert as_rows(out.evaluator, "evaluator") == ref_evaluator, f"step {t}"
        assert as_rows(out.external, "external") == ref_external, f"step {t}"
        for e in range(n):
            if done[e]:
                t_ep[e], option[e] = 0, None
                node[e] = rng.randrange(3)
            else:
                node[e] = j[e]
