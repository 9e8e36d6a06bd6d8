"""RodManipulator as the kit sees it: the GraphTask's graph, Selector, expert option and goal classes."""

from __future__ import annotations

import pytest
import torch
from cgraph_envs.rod_manipulator.graph_task import make_task
from tensordict import TensorDict

from cgraph_trl.task import env_sizes, parse_env_options


def test_task_describes_the_reference_graph():
    """Five nodes with the reference's directed neighbourhoods, the collision Selector, the expert option."""
    task = make_task()
    assert task.neighbours == ((0, 4), (1, 4), (2,), (3, 2), (4,)) and task.num_nodes == 5
    assert set(task.selectors) == {"contact"} and task.selector_label_key == "contact"
    assert set(task.external_agents) == {"expert"} and task.gym_id == "cgraph/RodManipulator-v0"
    assert parse_env_options(task, {"reference_floor_grouping": "true", "distance_term": "false"}) == {
        "reference_floor_grouping": True, "distance_term": False, "clip_angle_reward": False, "start": "rest",
        "substeps": None, "iterations": None, "engine": "vbd", "contact_tolerance": None}
    assert parse_env_options(task, ["start=grasped"])["start"] == "grasped"
    with pytest.raises(ValueError, match="'start' must be one of"):
        parse_env_options(task, ["start=held"])


def test_env_selector_and_expert_work_together():
    """The task's env reports its sizes; the Selector copies the env's contact node; the expert acts from a node."""
    task = make_task()
    env = task.make_env(2, device="cpu", seed=0, features=frozenset({"reset_nonfinite"}))
    assert env_sizes(env) == (23, 9, 30)
    td = env.reset()
    node = task.selectors["contact"](env)(td.clone())["node"]
    assert torch.equal(node, td["contact"])
    expert = task.external_agents["expert"].make(env)
    assert expert.option_length == 8
    option = TensorDict({"observation": td["observation"], ("option", "start_node"): torch.tensor([0, 3]),
                         ("option", "steps"): torch.tensor([0, 5])}, [2])
    action = expert(option)["action"]
    assert action.shape == (2, 9) and action[0, 8].item() == -1.0  # the first waypoint lifts the bases
    with pytest.raises(ValueError, match="reset_nonfinite"):
        task.make_env(1, features=frozenset({"linearisation"}))


def test_goal_classes_split_the_goal_range():
    """Each goal falls in exactly one of the four 90-degree classes; 270-360 is the showcase."""
    observation = torch.zeros(4, 23)
    observation[:, 22] = torch.tensor([1.0, 90.0, 269.0, 359.0])
    classes = make_task().goal_classes(observation)
    assert {name: mask.tolist() for name, mask in classes.items()} == {
        "0-90": [True, False, False, False], "90-180": [False, True, False, False],
        "180-270": [False, False, True, False], "270-360": [False, False, False, True]}
    assert make_task().showcase_classes == ("270-360",)


def test_the_networks_see_the_angles_scaled_unless_asked_for_raw_inputs():
    """The rod task scales tot_ang and the goal (degrees) by 1/180 at the networks' input, nothing else; the recipes'
    settings carry it to every learned network, and --network.no-scale-observation gives the reference's raw inputs."""
    from cgraph_trl.agents import make_sac_agent_kind
    from cgraph_trl.experiments.config import BufferConfig, NetworkConfig, OptimConfig, sac_settings
    from cgraph_trl.graph import ConfigurationGraph

    task = make_task()
    assert task.observation_scale == (1.0,) * 21 + (1.0 / 180.0,) * 2
    groups = (OptimConfig(lr=1e-4), BufferConfig(batch_size=8))
    settings = sac_settings(NetworkConfig(num_cells=8, depth=1), *groups, observation_scale=task.observation_scale)
    graph = ConfigurationGraph(task.neighbours, identifier_dim=4)
    for name in ("internal", "evaluator", "external"):
        kind, _ = make_sac_agent_kind(name, graph, obs_dim=23, action_dim=9, settings=settings)
        for net in (kind.updater.loss.actor.net, kind.updater.loss.critic.net):
            assert net.input_scale[21:23].tolist() == pytest.approx([1 / 180, 1 / 180])
            assert bool((net.input_scale[:21] == 1).all()) and bool((net.input_scale[23:] == 1).all())
    raw = sac_settings(NetworkConfig(num_cells=8, depth=1, scale_observation=False), *groups,
                       observation_scale=task.observation_scale)
    assert raw.observation_scale is None


def test_the_solver_settings_are_env_options():
    """``--env.options substeps=20 iterations=none`` refines the time step and keeps the default iterations."""
    task = make_task()
    options = parse_env_options(task, ["substeps=20", "iterations=none"])
    assert options["substeps"] == 20 and options["iterations"] is None
    env = task.make_env(1, seed=0, **options)
    params = env.sim.params
    assert (params.substeps, params.iterations, params.dt) == (20, 5, pytest.approx(0.005))
    with pytest.raises(ValueError, match="'substeps' must be a int"):
        parse_env_options(task, ["substeps=fine"])


def test_the_engine_is_an_env_option_with_its_own_solver_defaults():
    """``--env.options engine=mujoco`` builds the MuJoCo engine at its defaults (50 substeps, 100 iterations);
    an unknown engine is named."""
    task = make_task()
    options = parse_env_options(task, ["engine=mujoco"])
    env = task.make_env(1, seed=0, **options)
    params = env.sim.params
    assert (type(env.sim).__name__, params.engine, params.substeps, params.iterations) == (
        "MujocoRodManipulatorSim", "mujoco", 50, 100)
    with pytest.raises(ValueError, match="engine"):
        parse_env_options(task, ["engine=physx"])



def test_the_contact_band_is_an_env_option():
    """``--env.options contact_tolerance=5`` widens the contact label's band to the authors' alarm distance."""
    task = make_task()
    options = parse_env_options(task, ["contact_tolerance=5.0"])
    assert task.make_env(1, seed=0, **options).sim.params.contact_tolerance == 5.0
    assert task.make_env(1, seed=0).sim.params.contact_tolerance == 0.5
