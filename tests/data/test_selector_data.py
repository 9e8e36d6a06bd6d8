"""Selector data: the task's exploration policy on a real CartStemContactEnv, labels, and the checkpoint format."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.graph_task import REFERENCE_HOLD_STEPS
from cgraph_envs.cart_stem_contact.mdp import config_rule

from cgraph_trl.data.selector_data import collect_labelled_states, load_selector, save_selector
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.selector import AttentionSelector
from cgraph_trl.task import HeldSignExploration, UniformExploration

NUM_ENVS = 4
TIME_STEPS = 70  # more than two 30-step episodes per environment
NEIGHBOURS = [[0, 1], [0, 1, 2], [1, 2]]
REFERENCE = {"label_key": "config_rule", "exploration": HeldSignExploration(hold_steps=REFERENCE_HOLD_STEPS)}


@pytest.fixture(scope="module")
def collected():
    """States of the reference policy on 4 environments for 70 env steps, with both labels recorded."""
    env = CartStemContactEnv(NUM_ENVS, seed=3)
    data = collect_labelled_states(env, NUM_ENVS * TIME_STEPS, record_keys=("config_rule", "contact"),
                                   generator=torch.Generator().manual_seed(0), **REFERENCE)
    return data.reshape(TIME_STEPS, NUM_ENVS)  # rows are time-major


def test_shapes_and_exact_count():
    """The output holds exactly num_steps rows (a partial last env step is cut) with the documented entries."""
    data = collect_labelled_states(CartStemContactEnv(NUM_ENVS, seed=0), 10, generator=torch.Generator(), **REFERENCE)
    assert data.batch_size == torch.Size([10])
    assert data["observation"].shape == (10, 8) and data["observation"].dtype == torch.float32
    assert data["label"].shape == (10,) and data["label"].dtype == torch.int64
    assert data["action"].shape == (10, 1) and data["episode_step"].tolist() == [0] * 4 + [1] * 4 + [2] * 2


def test_episode_steps_follow_the_env_episodes(collected):
    """episode_step counts 0, 1, ... within each env's episode and restarts at 0 after the 30-action time-out."""
    step = collected["episode_step"]
    assert (step[0] == 0).all()
    restarted, advanced = step[1:] == 0, step[1:] == step[:-1] + 1
    assert (restarted | advanced).all()
    assert int(step.max()) == 29 and (step[1:][step[:-1] == 29] == 0).all()  # the 30th action ends the episode


def test_reference_policy_pattern(collected):
    """Step 0 draws +-1, steps 1-8 repeat that action exactly, later steps are uniform in [-1, 1] (not +-1)."""
    action, step = collected["action"][..., 0], collected["episode_step"]
    first = step == 0
    assert (action[first].abs() == 1).all()
    assert set(action[first].tolist()) == {-1.0, 1.0}  # both signs occur
    episode = torch.cumsum(first.long(), dim=0)  # per env: which episode each step belongs to
    held = torch.zeros_like(action)
    for t in range(TIME_STEPS):  # reference value: the action taken at this episode's step 0
        held[t] = torch.where(first[t], action[t], held[t - 1] if t else held[t])
    holding = step < REFERENCE_HOLD_STEPS
    assert torch.equal(action[holding], held[holding])
    assert int(holding.sum()) >= NUM_ENVS * REFERENCE_HOLD_STEPS * 2 and int(episode.max()) >= 3
    free = action[~holding]
    assert (free.abs() < 1).all() and free.min() < -0.5 and free.max() > 0.5 and free.std() > 0.4


def test_uniform_policy_never_holds():
    """UniformExploration draws a fresh U[-1, 1] action at every step, step 0 included."""
    data = collect_labelled_states(CartStemContactEnv(NUM_ENVS, seed=0), NUM_ENVS * 12, label_key="config_rule",
                                   exploration=UniformExploration(), generator=torch.Generator().manual_seed(1))
    action = data["action"][:, 0]
    assert (action.abs() < 1).all() and len(set(action.tolist())) == len(action)


def test_labels_are_the_rule_of_the_pre_action_observation(collected):
    """label = the geometric rule of the observation exactly; reset states (step 0) are "no contact" in fixed mode."""
    observation, label = collected["observation"], collected["label"]
    assert torch.equal(label, config_rule(observation))
    assert torch.equal(label, collected["config_rule"])
    assert (label[collected["episode_step"] == 0] == 1).all()  # starts are >= 3 cm from an obstacle, margin 2.83
    assert set(label.flatten().tolist()) == {0, 1, 2}  # the held +-1 phase reaches both obstacles


def test_observations_are_recorded_before_their_action(collected):
    """Replaying the recorded actions on a same-seed env reproduces every recorded observation before its action."""
    env = CartStemContactEnv(NUM_ENVS, seed=3)
    tensordict = env.reset()
    for t in range(TIME_STEPS):
        torch.testing.assert_close(tensordict["observation"], collected["observation"][t], rtol=0, atol=0)
        tensordict["action"] = collected["action"][t]
        _, tensordict = env.step_and_maybe_reset(tensordict)


def test_contact_label_key():
    """label_key="contact" labels with the simulated contact entry."""
    data = collect_labelled_states(CartStemContactEnv(NUM_ENVS, seed=1), NUM_ENVS * 20, label_key="contact",
                                   exploration=REFERENCE["exploration"], record_keys=("contact",),
                                   generator=torch.Generator().manual_seed(2))
    assert torch.equal(data["label"], data["contact"]) and set(data["label"].tolist()) <= {0, 1, 2}


def test_bad_arguments_raise():
    """A non-positive count or a missing entry raises ValueError naming the problem; a negative hold too."""
    env = CartStemContactEnv(2, seed=0)
    with pytest.raises(ValueError, match="num_steps"):
        collect_labelled_states(env, 0, **REFERENCE)
    with pytest.raises(ValueError, match="no entries"):
        collect_labelled_states(env, 4, label_key="node", exploration=UniformExploration())
    with pytest.raises(ValueError, match="hold_steps"):
        HeldSignExploration(hold_steps=-1)


def _selector(seed: int) -> AttentionSelector:
    torch.manual_seed(seed)
    return AttentionSelector(ConfigurationGraph(NEIGHBOURS, identifier_dim=8, names=("l", "n", "r")), 8, num_cells=16,
                             depth=2)


def test_checkpoint_round_trip(tmp_path):
    """load_selector rebuilds the same logits, with or without a graph; a given graph receives the identifiers."""
    selector = _selector(0)
    path = save_selector(tmp_path / "run" / "selector.pt", selector, metadata={"test_accuracy": 0.5})
    observation = torch.randn(32, 8)
    expected = selector.logits(observation)

    rebuilt = load_selector(path)
    torch.testing.assert_close(rebuilt.logits(observation), expected, rtol=0, atol=0)
    assert rebuilt.graph.names == ("l", "n", "r") and rebuilt.encoder.depth == 2

    graph = _selector(1).graph  # same neighbourhoods, other identifiers
    assert not torch.equal(graph.identifiers, selector.graph.identifiers)
    into = load_selector(path, graph=graph)
    assert into.graph is graph and torch.equal(graph.identifiers, selector.graph.identifiers)
    torch.testing.assert_close(into.logits(observation), expected, rtol=0, atol=0)

    checkpoint = torch.load(path, weights_only=True)
    assert torch.equal(checkpoint["identifiers"], selector.graph.identifiers)
    assert checkpoint["graph"]["neighbours"] == [[0, 1], [1, 0, 2], [2, 1]] and checkpoint["metadata"] == {
        "test_accuracy": 0.5}


def test_checkpoint_rejects_mismatches(tmp_path):
    """Another graph, another file format or a non-attention selector raise a clear error."""
    path = save_selector(tmp_path / "selector.pt", _selector(0))
    with pytest.raises(ValueError, match="differs"):
        load_selector(path, graph=ConfigurationGraph([[0, 1], [0, 1]], identifier_dim=8))
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a Selector checkpoint"):
        load_selector(tmp_path / "other.pt")
    with pytest.raises(TypeError, match="AttentionSelector"):
        save_selector(tmp_path / "x.pt", torch.nn.Linear(2, 2))
