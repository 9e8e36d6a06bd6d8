"""The task description: option parsing, env sizes from specs, exploration policies, offered-agent checks, and the
CartStemContact task as a real instance (its Selectors agree with the env's own labels)."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest
import torch
from cgraph_envs import TASKS, make_task
from tensordict import TensorDict

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments.config import EnvConfig
from cgraph_trl.experiments.training import make_env, make_warmup
from cgraph_trl.task import (
    AgentOffer,
    GraphTask,
    HeldSignExploration,
    Method,
    RecipeDefaults,
    UniformExploration,
    check_agent_choice,
    check_selector_choice,
    env_sizes,
    parse_env_options,
)


@dataclasses.dataclass(frozen=True)
class _Options:
    mode: Literal["a", "b"] = "a"
    scale: float = 1.0
    count: int = 2
    flag: bool = False


def _task(**overrides) -> GraphTask:
    fields = dict(name="toy", make_env=lambda *a, **k: None, neighbours=((0, 1), (1,)), node_names=("x", "y"),
                  selectors={"rule": lambda env: None}, label_keys={}, selector_label_key="label",
                  exploration=UniformExploration(), env_options=_Options)
    return GraphTask(**{**fields, **overrides})


def test_env_options_are_typed_checked_and_named():
    """key=value strings become the dataclass's types; an unknown key, a bad Literal or a bad number is named."""
    task = _task()
    assert parse_env_options(task, ["mode=b", "scale=0.5", "count=3", "flag=true"]) == \
        {"mode": "b", "scale": 0.5, "count": 3, "flag": True}
    assert parse_env_options(task, None) == {"mode": "a", "scale": 1.0, "count": 2, "flag": False}
    for options, message in ((["mode=c"], r"'mode' must be one of \['a', 'b'\]"),
                             (["scale=fast"], "'scale' must be a float"), (["count=2.5"], "'count' must be a int"),
                             (["flag=maybe"], "'flag' must be a bool"), (["size=3"], r"no env option\(s\) \['size'\]"),
                             (["mode"], "key=value")):
        with pytest.raises(ValueError, match=message):
            parse_env_options(task, options)
    with pytest.raises(ValueError, match="takes no env options"):
        parse_env_options(_task(env_options=None), ["mode=a"])


def test_task_validation_and_choices():
    """Mismatched names, no Selector, a reserved agent name and an unknown choice are refused with their names."""
    with pytest.raises(ValueError, match="2 node names for 3 nodes"):
        _task(neighbours=((0,), (1,), (2,)))
    with pytest.raises(ValueError, match="offers no Selector"):
        _task(selectors={})
    with pytest.raises(ValueError, match="kit's own"):
        _task(internal_agents={"sac": None})
    task = _task()
    check_selector_choice(task, "learned")
    check_agent_choice(task, "internal", "sac")
    with pytest.raises(ValueError, match=r"no internal agent 'qp'; choose from \['sac'\]"):
        check_agent_choice(task, "internal", "qp")
    with pytest.raises(ValueError, match=r"no Selector 'oracle'; choose from \['rule', 'learned'\]"):
        check_selector_choice(task, "oracle")


def test_recipe_defaults_are_typed_and_checked_against_the_task():
    """An unknown or mistyped default, a run length below 1, an agent or Selector the task does not offer and a
    swap outside the graph are refused with their names; unset fields are the recipes' own defaults."""
    assert _task().defaults == RecipeDefaults()
    assert (RecipeDefaults().internal, RecipeDefaults().total_frames, RecipeDefaults().transfer_swaps) == \
        ("sac", 100_000, None)
    with pytest.raises(TypeError, match="unexpected keyword argument 'totl_frames'"):
        RecipeDefaults(totl_frames=10)
    for fields, error, message in (
            ({"total_frames": "60k"}, TypeError, "RecipeDefaults.total_frames must be an int, got '60k'"),
            ({"sac_total_frames": 0}, ValueError, "RecipeDefaults.sac_total_frames must be >= 1, got 0"),
            ({"internal": None}, TypeError, "RecipeDefaults.internal must be a non-empty string, got None"),
            ({"selector": 3}, TypeError, "RecipeDefaults.selector must be a non-empty string or None, got 3"),
            ({"transfer_swaps": {"all": [0, 1]}}, TypeError, r"a tuple of node indices, got 'all': \[0, 1\]"),
            ({"transfer_swaps": {"all": (-1,)}}, ValueError, r"transfer_swaps\['all'\] has a negative node")):
        with pytest.raises(error, match=message):
            RecipeDefaults(**fields)
    with pytest.raises(TypeError, match="defaults must be a RecipeDefaults, got {'internal': 'qp'}"):
        _task(defaults={"internal": "qp"})
    with pytest.raises(ValueError, match=r"no internal agent 'qp'; choose from \['sac'\]"):
        _task(defaults=RecipeDefaults(internal="qp"))
    with pytest.raises(ValueError, match="no external agent 'expert'"):
        _task(defaults=RecipeDefaults(external="expert"))
    with pytest.raises(ValueError, match="no Selector 'contact'"):
        _task(defaults=RecipeDefaults(selector="contact"))
    with pytest.raises(ValueError, match=r"transfer swap 'far' names nodes \(1, 2\) of a 2-node graph"):
        _task(defaults=RecipeDefaults(transfer_swaps={"far": (1, 2)}))
    assert _task(defaults=RecipeDefaults(selector="rule", transfer_swaps={"y": (1,)})).defaults.transfer_swaps == \
        {"y": (1,)}
    row = Method("x", "recipes/train_graph.py", (), "x", "graph", study="x.md")
    assert _task(methods=(row,)).methods == (row,)
    with pytest.raises(TypeError, match="methods must be a tuple of Method"):
        _task(methods=[row])
    with pytest.raises(ValueError, match="a name of its own and a study page"):
        _task(methods=(row, dataclasses.replace(row, study=None)))


def test_the_warmup_choices_need_what_the_task_offers():
    """--collector.warmup: "rule" needs the task's Evaluator rule and a share in [0, 1], "demonstrator" its
    demonstrator; "rule" hands the controller the rule, its share and agents that act; an unknown choice is named."""
    for warmup, message in (("rule", "offers no Evaluator rule"), ("demonstrator", "offers no demonstrator"),
                            ("scripted", "must be 'uniform', 'demonstrator', 'agents' or 'rule', got 'scripted'")):
        with pytest.raises(ConfigError, match=message):
            make_warmup(_task(), warmup, env=None)
    rule = object()  # make_warmup builds the offer for the env and hands it on unchanged
    task = _task(evaluator_rule=AgentOffer(make=lambda env: rule))
    assert make_warmup(task, "rule", env=None, rule_share=0.25) == {
        "warmup_policy": None, "warmup_agents": True, "warmup_evaluator": rule, "warmup_evaluator_share": 0.25}
    assert make_warmup(task, "agents", env=None) == {"warmup_policy": None, "warmup_agents": True}
    with pytest.raises(ConfigError, match=r"--evaluator.warmup-rule-share must lie in \[0, 1\], got -0.1"):
        make_warmup(task, "rule", env=None, rule_share=-0.1)


def test_held_sign_exploration_holds_then_draws_uniform():
    """Episode step 0 draws +-1, later held steps repeat it, steps past the hold are uniform in (-1, 1)."""
    policy, generator = HeldSignExploration(hold_steps=2), torch.Generator().manual_seed(0)
    held = torch.zeros(64, 1)
    first, held = policy(torch.zeros(64, dtype=torch.long), held, generator)
    again, held = policy(torch.ones(64, dtype=torch.long), held, generator)
    later, _ = policy(torch.full((64,), 2), held, generator)
    assert set(first.flatten().tolist()) == {-1.0, 1.0} and torch.equal(first, again)
    assert (later.abs() < 1).all()
    uniform, same = UniformExploration()(torch.zeros(64, dtype=torch.long), held, generator)
    assert (uniform.abs() < 1).all() and same is held


def test_the_registry_and_env_sizes_from_specs():
    """Every registered task loads; the CartStemContact env's sizes come from its specs; a bad name is named."""
    assert "cart_stem_contact" in TASKS
    task = make_task("cart_stem_contact")
    env = task.make_env(3, seed=0)
    assert env_sizes(env) == (8, 1, 30)
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        make_task("nope")
    with pytest.raises(ValueError, match="cannot load"):
        make_task("cgraph_envs.cart_stem_contact.graph_task:no_such_function")
    with pytest.raises(ValueError, match="offers the env features"):
        task.make_env(1, seed=0, features=frozenset({"teleport"}))


@pytest.mark.parametrize("name", sorted(TASKS))
def test_a_stacked_evaluation_env_plays_an_unstacked_runs_episodes_in_every_block(name):
    """The recipes' evaluation env for 3 stacked runs (make_env with blocks=3) starts, in each block, the episodes of
    the evaluation env of one run (same seed, reseeded as the trainer does), so stacked and single runs are evaluated
    on the same fixed episodes."""
    task = make_task(name)
    single, stacked = (make_env(task, EnvConfig(), 2 * runs, seed=0, blocks=runs) for runs in (1, 3))
    for env in (single, stacked):
        env.set_seed(1_000_003)
    expected, observed = single.reset()["observation"], stacked.reset()["observation"]
    assert torch.equal(observed.view(3, 2, -1), expected.expand(3, 2, -1))


def test_cart_stem_contact_task_selectors_agree_with_the_env_labels():
    """Along random episodes the task's rule Selector equals the env's config_rule and its contact Selector equals
    the simulated contact; the QP offer builds on an env with the linearisation it asks for; goal classes
    partition the episodes."""
    task = make_task("cart_stem_contact")
    env = task.make_env(16, seed=3, features=task.env_features("qp"))
    rule, contact = task.selectors["rule"](env), task.selectors["contact"](env)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(30):
        for selector, key in ((rule, "config_rule"), (contact, "contact")):
            out = selector(TensorDict({k: td[k] for k in selector.in_keys}, batch_size=[16]))
            assert torch.equal(out["node"], td[key])
        seen |= set(td["contact"].tolist())
        td["action"] = torch.rand(16, 1, generator=generator) * 2 - 1
        td = env.step_and_maybe_reset(td)[1]
    assert seen == {0, 1, 2}
    assert task.internal_agents["qp"].make(env).max_step == pytest.approx(0.6)
    classes = task.goal_classes(env.reset()["observation"])
    total = sum(mask.long() for mask in classes.values())
    assert torch.equal(total, torch.ones(16, dtype=torch.long))


def test_cart_stem_contact_evaluator_rule_heads_for_the_contact_opposite_the_goal():
    """From every node, toward each goal class (obstacles at -5 and 5 cm): the node the rule chooses is the right
    contact for a goal behind the left obstacle, the left contact for one behind the right, the free node for a free
    goal, by way of the free node where the wanted one is no neighbour; its choice is one of the node's slots."""
    task = make_task("cart_stem_contact")
    env = task.make_env(1, seed=0)
    rule = task.evaluator_rule.make(env)
    goals, nodes = torch.tensor([-4.0, 4.0, 0.0]).repeat(3), torch.tensor([0, 1, 2]).repeat_interleave(3)
    observation = torch.tensor([0.0, 0.0, -5.0, 5.0, 2.0, 1.0, 2.0, 0.0]).repeat(9, 1)
    observation[:, 7] = goals
    out = rule(TensorDict({"node": nodes, "observation": observation}, batch_size=[9]))
    #            goal:  behind left, behind right, free  (rows: from node 0 "left", 1 "free", 2 "right")
    assert out["evaluator", "goal"].tolist() == [1, 0, 1,
                                                 2, 0, 1,
                                                 2, 1, 1]
    slots = out["evaluator", "slot"]
    assert torch.equal(rule.neighbour_index[nodes, slots], out["evaluator", "goal"])
    assert torch.equal(out["evaluator", "probs"].argmax(-1), slots) and bool(rule.neighbour_mask[nodes, slots].all())
