"""cgraph_envs: batched NVIDIA Warp soft-robot simulators with TorchRL and Gymnasium faces.

Importing this package registers the Gymnasium ids and nothing heavier: torch, TorchRL and Warp load only when an
environment class is first used, so ``import cgraph_envs`` is cheap.

- :class:`CartStemContactEnv` (TorchRL ``EnvBase``, ``batch_size=[num_envs]``) and the Gymnasium id
  ``cgraph/CartStemContact-v0`` (single environment, numpy).
- :class:`RodManipulatorEnv` and ``cgraph/RodManipulator-v0``: two soft fingers turning a bar (NVIDIA Newton).
- :func:`make_task` describes an environment to the kit (:class:`cgraph_trl.task.GraphTask`): the recipes'
  ``--task <name>`` looks its name up in :data:`TASKS`.

Both ``import cgraph_envs; gym.make("cgraph/CartStemContact-v0")`` and, with no import first,
``gym.make("cgraph_envs:cgraph/CartStemContact-v0")`` work.

Example:
    >>> import gymnasium as gym
    >>> import cgraph_envs
    >>> "cgraph/CartStemContact-v0" in gym.registry
    True
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym

from .lazy import lazy_getattr

if TYPE_CHECKING:
    from .cart_stem_contact import CartStemContactEnv
    from .rod_manipulator import RodManipulatorEnv

__all__ = ["CART_STEM_CONTACT_ID", "ROD_MANIPULATOR_ID", "TASKS", "CartStemContactEnv", "RodManipulatorEnv",
           "make_task"]

CART_STEM_CONTACT_ID = "cgraph/CartStemContact-v0"
"""Gymnasium id of the single-environment CartStemContact."""

if CART_STEM_CONTACT_ID not in gym.registry:
    # The env truncates after 30 actions itself (max_episode_steps is its own argument), so no TimeLimit wrapper.
    gym.register(id=CART_STEM_CONTACT_ID, entry_point="cgraph_envs.cart_stem_contact.gym:CartStemContactGymEnv")

ROD_MANIPULATOR_ID = "cgraph/RodManipulator-v0"
"""Gymnasium id of the single-environment RodManipulator."""

if ROD_MANIPULATOR_ID not in gym.registry:
    gym.register(id=ROD_MANIPULATOR_ID, entry_point="cgraph_envs.rod_manipulator.gym:RodManipulatorGymEnv")


TASKS: dict[str, str] = {
    "cart_stem_contact": "cgraph_envs.cart_stem_contact.graph_task:make_task",
    "rod_manipulator": "cgraph_envs.rod_manipulator.graph_task:make_task",
}
"""Graph tasks by name (``--task``): ``"module:function"`` of each environment's ``make_task() -> GraphTask``."""


def make_task(name: str) -> Any:
    """The :class:`cgraph_trl.task.GraphTask` of a registered environment, or of ``"package.module:function"``
    (a task of your own package).

    Raises:
        ValueError: An unknown name (the message lists the registered ones).
    """
    import importlib

    target = TASKS.get(name, name if ":" in name else None)
    if target is None:
        raise ValueError(f"unknown task {name!r}: choose from {sorted(TASKS)} or give 'package.module:make_task'")
    module, _, function = target.partition(":")
    try:
        factory = getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"task {name!r}: cannot load {target!r} ({error})") from None
    return factory()


__getattr__ = lazy_getattr(__name__, {"CartStemContactEnv": ".cart_stem_contact.env",
                                      "RodManipulatorEnv": ".rod_manipulator.env"})
