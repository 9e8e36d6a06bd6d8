"""cgraph_envs: batched NVIDIA Warp soft-robot simulators with TorchRL and Gymnasium faces.

Importing this package registers the Gymnasium ids and nothing heavier: torch, TorchRL and Warp load only when an
environment class is first used, so ``import cgraph_envs`` is cheap.

- :class:`CartStemContactEnv` (TorchRL ``EnvBase``, ``batch_size=[num_envs]``) and the Gymnasium id
  ``cgraph/CartStemContact-v0`` (single environment, numpy).
- ``RodManipulatorEnv`` and ``cgraph/RodManipulator-v0`` are planned (the authors' BarManipulator); they are not
  part of this package yet.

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

if TYPE_CHECKING:
    from .cart_stem_contact import CartStemContactEnv

__all__ = ["CART_STEM_CONTACT_ID", "CartStemContactEnv"]

CART_STEM_CONTACT_ID = "cgraph/CartStemContact-v0"
"""Gymnasium id of the single-environment CartStemContact."""

if CART_STEM_CONTACT_ID not in gym.registry:
    # The env truncates after 30 actions itself (max_episode_steps is its own argument), so no TimeLimit wrapper.
    gym.register(id=CART_STEM_CONTACT_ID, entry_point="cgraph_envs.cart_stem_contact.gym:CartStemContactGymEnv")


def __getattr__(name: str) -> Any:
    """Load environment classes on first use, keeping the package import free of torch and Warp."""
    if name == "CartStemContactEnv":
        from .cart_stem_contact.env import CartStemContactEnv

        return CartStemContactEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
