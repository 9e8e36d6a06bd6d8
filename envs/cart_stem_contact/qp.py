"""The ProxSuite QP internal agent of CartStemContact: move the cart so that the tip x goes to the goal x.

The kit's :class:`~cgraph_trl.modules.qp.QPInternalAgent` solves the batched box-constrained least squares; this
module says what it means here (docs/envs/cart_stem_contact.md#qp-linearisation): the actuator is the cart, the
effector the tip x, the sensitivity the simulator's ``tip_sensitivity`` and the bounds come from the simulator's own
speed limit and the episode's cart range.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cgraph_trl.modules.qp import QPInternalAgent

from .sim import CartStemContactParams

__all__ = ["CartStemContactQPAgent"]


class CartStemContactQPAgent(TensorDictModuleBase):
    """The QP internal agent of CartStemContact.

    Per environment, m = p = 1: u is the cart displacement over the action [cm], y0 = x_tip, S = d x_tip / d x_cart
    (the environment's ``tip_sensitivity``, built with ``linearisation=True``), y_goal = x_goal. The bounds combine
    the speed limit |u| <= max_speed * dt * substeps of the simulator's parameters (0.6 cm per action by default)
    and the cart range |x_cart + u| <= max_move; where the cart already lies farther out than one action can
    correct, the box is the full-speed move back toward the range. The action is the cart target in the environment's
    normalised units: clip((x_cart + u) / max_move, -1, 1).

    Reads ``observation`` [N, 8] (x_cart at index 0, x_tip at 1, x_goal at 7), ``tip_sensitivity`` [N, 1] and
    ``max_move`` [N, 1]; writes ``action`` [N, 1].

    Args:
        params: The simulator's parameters (speed limit, substep, substeps per action); build the agent of an
            environment with :meth:`for_env` so that an environment with other parameters gets the right bounds.

    Keyword Args:
        solver: The :class:`QPInternalAgent` (default: a new one with its defaults); its ``fallbacks`` count the
            fallback (hold-position) actions.

    Example:
        >>> env = CartStemContactEnv(4, linearisation=True)  # doctest: +SKIP
        >>> agent = CartStemContactQPAgent.for_env(env)  # doctest: +SKIP
        >>> td = agent(env.reset())  # doctest: +SKIP
    """

    def __init__(self, params: CartStemContactParams | None = None, *, solver: QPInternalAgent | None = None) -> None:
        super().__init__()
        params = CartStemContactParams() if params is None else params
        self.max_step = float(params.max_speed) * float(params.dt) * int(params.substeps)
        self.solver = solver if solver is not None else QPInternalAgent()
        self.in_keys = ["observation", "tip_sensitivity", "max_move"]
        self.out_keys = ["action"]

    @classmethod
    def for_env(cls, env, *, solver: QPInternalAgent | None = None) -> CartStemContactQPAgent:
        """The agent of ``env`` (a ``CartStemContactEnv`` built with ``linearisation=True``), with its parameters.

        Raises:
            ValueError: The env does not output ``tip_sensitivity``.
        """
        if not getattr(env, "linearisation", False):
            raise ValueError("the QP agent reads 'tip_sensitivity': build the CartStemContactEnv with "
                             "linearisation=True")
        return cls(env.sim.params, solver=solver)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the QP action for every environment of ``tensordict`` (batch size [N])."""
        observation = tensordict.get("observation")
        sensitivity = tensordict.get("tip_sensitivity")
        max_move = tensordict.get("max_move")
        n = observation.shape[0]
        if observation.ndim != 2 or observation.shape[-1] != 8:
            raise ValueError(f"observation must have shape [N, 8], got {list(observation.shape)}.")
        for name, value in (("tip_sensitivity", sensitivity), ("max_move", max_move)):
            if tuple(value.shape) != (n, 1):
                raise ValueError(f"{name} must have shape [{n}, 1], got {list(value.shape)}.")
        if bool((max_move <= 0).any()):
            raise ValueError("max_move must be positive (it normalises the action).")
        x_cart, x_tip, x_goal = observation[:, 0:1], observation[:, 1:2], observation[:, 7:8]
        lower = (-max_move - x_cart).clamp(-self.max_step, self.max_step)
        upper = (max_move - x_cart).clamp(-self.max_step, self.max_step)
        move = self.solver(x_tip, sensitivity.unsqueeze(-1), x_goal, lower, upper)
        action = ((x_cart + move) / max_move).clamp(-1.0, 1.0)
        tensordict.set("action", action.to(observation.dtype))
        return tensordict

