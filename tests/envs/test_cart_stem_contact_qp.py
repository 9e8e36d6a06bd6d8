"""The CartStemContact QP internal agent: its bounds from the simulator's parameters and its effect in the Warp
simulator."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from cgraph_envs import CartStemContactEnv
from cgraph_envs.cart_stem_contact.qp import CartStemContactQPAgent
from tensordict import TensorDict

EPS = 1e-3  # the QP's regularising energy


def cart_td(x_cart, x_tip, x_goal, sensitivity, max_move):
    n = len(x_cart)
    observation = torch.zeros(n, 8)
    observation[:, 0], observation[:, 1], observation[:, 7] = (torch.tensor(v) for v in (x_cart, x_tip, x_goal))
    observation[:, 2], observation[:, 3], observation[:, 4:7] = -6.0, 6.0, torch.tensor([2.0, 1.0, 2.0])
    return TensorDict({"observation": observation, "tip_sensitivity": torch.tensor(sensitivity)[:, None],
                       "max_move": torch.tensor(max_move)[:, None]}, batch_size=[n])


def test_cart_adapter_bounds_and_action():
    """The cart move is the 1-D QP under |u| <= 0.6 cm and |x_cart + u| <= max_move; action = (x_cart + u) / M."""
    agent = CartStemContactQPAgent()
    assert agent.max_step == pytest.approx(0.6)
    td = agent(cart_td(x_cart=[0.0, 0.0, 7.8, 2.0, 9.0], x_tip=[1.0, 1.0, 7.0, 2.0, 9.0],
                       x_goal=[1.1, -5.0, 10.0, 1.0, 0.0], sensitivity=[1.0, 0.8, 1.0, 0.0, 1.0],
                       max_move=[8.0, 8.0, 8.0, 8.0, 8.0]))
    u = [
        0.1 / (1 + EPS),  # free move, inside both bounds
        -0.6,  # speed limit active
        0.2,  # cart range active: x_cart + u <= 8
        0.0,  # no sensitivity: nothing to gain
        -0.6,  # cart beyond the range: full-speed move back
    ]
    x_cart = torch.tensor([0.0, 0.0, 7.8, 2.0, 9.0])
    expected = ((x_cart + torch.tensor(u)) / 8.0).clamp(-1, 1)
    torch.testing.assert_close(td["action"][:, 0], expected, atol=1e-6, rtol=0)
    assert td["action"].shape == (5, 1) and int(agent.solver.fallbacks) == 0


def test_cart_adapter_reduces_tip_error_in_the_environment():
    """From a free-space start, QP actions drive |x_tip - x_goal| to the success radius in the Warp simulator."""
    env = CartStemContactEnv(4, linearisation=True, seed=0)
    goals = torch.tensor([2.5, -2.5, 1.0, -1.5])
    pins = {"x_left": torch.full((4,), -6.0), "x_right": torch.full((4,), 6.0), "x_cart": torch.zeros(4),
            "x_goal": goals}
    out = env.reset_tensors(pins=pins)
    agent = CartStemContactQPAgent.for_env(env)
    error0 = (out["observation"][:, 1] - goals).abs()
    errors = []
    for _ in range(20):
        td = agent(TensorDict({key: out[key] for key in agent.in_keys}, batch_size=[4]))
        out = env.step_tensors(td["action"])
        errors.append((out["observation"][:, 1] - goals).abs())
    errors = torch.stack(errors)
    assert (out["contact"] == 1).all()  # stayed in free space
    assert (errors[-1] < 0.15).all() and (errors[-1] < 0.1 * error0).all()
    assert int(agent.solver.fallbacks) == 0


def test_cart_adapter_reads_its_bounds_from_the_environment():
    """An environment built with another speed limit or substep count gets the matching per-action move bound; an
    environment without the linearisation is refused with a message saying how to build it."""
    env = CartStemContactEnv(2, linearisation=True, seed=0)
    slow = dataclasses.replace(env.sim.params, max_speed=1.0, substeps=20)
    assert CartStemContactQPAgent.for_env(env).max_step == pytest.approx(0.6)
    assert CartStemContactQPAgent(slow).max_step == pytest.approx(0.2)
    assert CartStemContactQPAgent.for_env(CartStemContactEnv(2, linearisation=True, seed=0, params=slow)).max_step \
        == pytest.approx(0.2)
    with pytest.raises(ValueError, match="linearisation=True"):
        CartStemContactQPAgent.for_env(CartStemContactEnv(2, seed=0))
