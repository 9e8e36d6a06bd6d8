"""CartStemContact: a clamped elastic stem on a sliding cart, bent around diamond obstacles to reach a goal x.

Modules: ``kernels`` (Warp kernels), ``sim`` (``CartStemContactSim``, Warp arrays only), ``mdp`` (the MDP:
reset distribution, observation, reward, rule label; pure torch), ``env`` (``CartStemContactEnv``, TorchRL), ``gym``
(``CartStemContactGymEnv``, Gymnasium), ``render`` (RGB frames, GIF/MP4), ``graph_task`` (the task as the kit sees
it) and ``study_methods`` (its studies' rows of ``recipes/compare.py``). Classes load on first use so that
importing the package pulls in neither TorchRL nor Warp.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_getattr

if TYPE_CHECKING:
    from .env import CartStemContactEnv
    from .gym import CartStemContactGymEnv

__all__ = ["CartStemContactEnv", "CartStemContactGymEnv"]

__getattr__ = lazy_getattr(__name__, {"CartStemContactEnv": ".env", "CartStemContactGymEnv": ".gym"})
