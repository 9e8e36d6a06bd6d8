"""Selector data: labelled states from an exploration policy, and the Selector checkpoint format.

:func:`collect_labelled_states` drives a batched environment with the task's exploration policy
(docs/method.md#selector-training) and labels every pre-action observation, so that the attention Selector can be
trained by :func:`~cgraph_trl.objectives.selector.train_selector`. :func:`save_selector` / :func:`load_selector`
write and read a trained Selector together with the graph it belongs to, so that a graph-training recipe can start
from it.

Checkpoint format (:data:`SELECTOR_CHECKPOINT_FORMAT`, one ``torch.save`` dict, readable with ``weights_only=True``):

====================  ==========================================================================================
key                   content
====================  ==========================================================================================
``format``            ``"cgraph_trl.attention_selector/1"``
``state_dict``        ``AttentionSelector.state_dict()`` on the CPU: ``encoder.*`` and ``graph.*`` (the trained
                      identifiers ``graph.identifiers`` [num_nodes, d] and the graph's index buffers)
``identifiers``       the trained node identifiers h, float32 [num_nodes, d] (a copy of
                      ``state_dict["graph.identifiers"]``, for readers that do not build a Selector)
``graph``             ``{"neighbours": [[node, *neighbours] per node, slot order], "identifier_dim": d,
                      "names": [...], "goal_code_mode": str}``: enough to rebuild the ``ConfigurationGraph``
``encoder``           ``{"obs_dim": int, "num_cells": int, "depth": int}``: the encoder F's sizes
``metadata``          free JSON-like dict given by the writer (label key, accuracies, the recipe's config)
====================  ==========================================================================================

Example:
    >>> env = task.make_env(4, seed=0)  # task = cgraph_envs.make_task(name)  # doctest: +SKIP
    >>> data = collect_labelled_states(env, 60, label_key=task.selector_label_key, exploration=task.exploration,
    ...                                generator=torch.Generator().manual_seed(0))  # doctest: +SKIP
    >>> data["observation"].shape, data["label"].shape  # doctest: +SKIP
    (torch.Size([60, obs_dim]), torch.Size([60]))
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from numbers import Integral
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.modules.selector import AttentionSelector
from cgraph_trl.task import ExplorationPolicy

__all__ = [
    "SELECTOR_CHECKPOINT_FORMAT",
    "collect_labelled_states",
    "load_selector",
    "load_selector_checkpoint",
    "save_selector",
]

SELECTOR_CHECKPOINT_FORMAT = "cgraph_trl.attention_selector/1"
"""Value of the ``format`` entry of a Selector checkpoint (see the module docstring)."""


def collect_labelled_states(
    env: EnvBase,
    num_steps: int,
    *,
    label_key: str,
    exploration: ExplorationPolicy,
    record_keys: Sequence[str] = (),
    generator: torch.Generator | None = None,
    progress: bool = False,
) -> TensorDict:
    """Run the exploration policy on all of the env's environments at once and label each pre-action observation.

    Every environment is reset first, so each one starts at episode step 0. The policy follows each environment's
    own episode step (it restarts after every ``done``, success or time-out, through ``env.step_and_maybe_reset``),
    e.g. :class:`~cgraph_trl.task.HeldSignExploration` holds a random +-1 action for its first steps, then draws
    uniform actions. The rows are ordered time-major (all environments at time 0, then time 1, ...) and cut to
    exactly ``num_steps``.

    Args:
        env: A batched environment with batch size [N], an ``"observation"`` entry, actions in [-1, 1] and the
            entries ``label_key`` and ``record_keys`` in its reset and step outputs.
        num_steps: Labelled states to return in total, over all N environments (ceil(num_steps / N) env steps).

    Keyword Args:
        label_key: The env entry used as the label [N] int64 (the task's ``selector_label_key``).
        exploration: The exploration policy (the task's ``exploration``).
        record_keys: Further per-state entries to keep (e.g. the other label), each as the env returns it.
        generator: Generator of the policy's random draws (on the env's device); ``None`` uses torch's global RNG.
        progress: Show a progress bar over env steps.

    Returns:
        TensorDict of batch size [num_steps] with ``observation`` [num_steps, obs_dim] (before the action),
        ``label`` [num_steps] int64, ``action`` [num_steps, *action_shape] (the action taken from that state),
        ``episode_step`` [num_steps] int64 (0 for the first action of an episode) and every ``record_keys`` entry.

    Raises:
        ValueError: ``num_steps`` is not a positive integer, the env is not batched over one dimension, or a
            requested entry is missing from the env's outputs.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, Integral) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}.")
    if len(env.batch_size) != 1:
        raise ValueError(f"collect_labelled_states needs an env batched as [N], got batch size {env.batch_size}.")
    num_envs = env.batch_size[0]
    action_shape = env.action_spec.shape[1:]
    device = env.device
    time_steps = math.ceil(num_steps / num_envs)

    tensordict = env.reset()
    keys = ["observation", label_key, *record_keys]
    missing = [key for key in keys if key not in tensordict.keys()]
    if missing:
        raise ValueError(f"collect_labelled_states: the env outputs have no entries {missing}; "
                         f"it has {sorted(map(str, tensordict.keys()))}.")
    recorded = {key: torch.empty((time_steps, *tensordict.get(key).shape), dtype=tensordict.get(key).dtype,
                                 device=device) for key in keys}
    actions = torch.empty((time_steps, num_envs, *action_shape), device=device)
    episode_steps = torch.empty((time_steps, num_envs), dtype=torch.int64, device=device)

    episode_step = torch.zeros(num_envs, dtype=torch.int64, device=device)
    held = torch.zeros((num_envs, *action_shape), device=device)
    for t in tqdm(range(time_steps), desc="labelled states", disable=not progress):
        action, held = exploration(episode_step, held, generator)
        for key in keys:
            recorded[key][t] = tensordict.get(key)
        actions[t] = action
        episode_steps[t] = episode_step
        tensordict.set("action", action)
        stepped, tensordict = env.step_and_maybe_reset(tensordict)
        done = stepped.get(("next", "done")).reshape(num_envs)
        episode_step = torch.where(done, 0, episode_step + 1)

    def flat(values: torch.Tensor) -> torch.Tensor:
        return values.reshape(time_steps * num_envs, *values.shape[2:])[:num_steps]

    out = {key: flat(recorded[key]) for key in record_keys}
    out.update(observation=flat(recorded["observation"]), label=flat(recorded[label_key]).long(),
               action=flat(actions), episode_step=flat(episode_steps))
    return TensorDict(out, batch_size=[num_steps], device=device)


def save_selector(path: str | Path, selector: AttentionSelector, *, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write a trained Selector and its graph in the :data:`SELECTOR_CHECKPOINT_FORMAT` (module docstring).

    Args:
        path: File to write (its folder is created).
        selector: The trained attention Selector.

    Keyword Args:
        metadata: Plain values (numbers, strings, lists, dicts) stored alongside, e.g. the label key and accuracies.

    Returns:
        The path written.

    Raises:
        TypeError: ``selector`` is not an :class:`AttentionSelector`.
        ValueError: The encoder's hidden layers do not all have the same width (``AttentionSelector`` builds
            equal widths only, so such a Selector could not be rebuilt).
    """
    if not isinstance(selector, AttentionSelector):
        raise TypeError(f"save_selector needs an AttentionSelector, got {type(selector).__name__}.")
    widths = list(selector.encoder.num_cells)
    if len(set(widths)) > 1:
        raise ValueError(f"save_selector: encoder hidden widths {widths} are not all equal.")
    graph = selector.graph
    checkpoint = {
        "format": SELECTOR_CHECKPOINT_FORMAT,
        "state_dict": {name: value.detach().cpu() for name, value in selector.state_dict().items()},
        "identifiers": graph.identifiers.detach().cpu().clone(),
        "graph": {
            "neighbours": [graph.neighbours_of(node) for node in range(graph.num_nodes)],
            "identifier_dim": graph.identifier_dim,
            "names": list(graph.names),
            "goal_code_mode": graph.goal_code_mode,
        },
        "encoder": {"obs_dim": selector.encoder.in_features, "num_cells": widths[0] if widths else 0,
                    "depth": selector.encoder.depth},
        "metadata": dict(metadata or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, path)
    return path


def load_selector_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a Selector checkpoint as its raw dict (CPU tensors), checking its format.

    Raises:
        ValueError: The file is not a Selector checkpoint of this format.
    """
    checkpoint = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != SELECTOR_CHECKPOINT_FORMAT:
        found = checkpoint.get("format") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ValueError(f"{path} is not a Selector checkpoint of format {SELECTOR_CHECKPOINT_FORMAT!r} "
                         f"(found {found!r}).")
    return checkpoint


def load_selector(
    path: str | Path,
    *,
    graph: ConfigurationGraph | None = None,
    observation_key: str = "observation",
    node_key: str = "node",
    probs_key: str = "node_probs",
) -> AttentionSelector:
    """Rebuild a trained Selector from :func:`save_selector`'s file.

    Given a ``graph``, the trained identifiers are copied into it (so the Evaluator and external agents that share
    this graph read the Selector's h_i) and the Selector is placed on the graph's device; otherwise a new
    ``ConfigurationGraph`` is built from the stored neighbourhoods, on the CPU.

    Args:
        path: The checkpoint file.

    Keyword Args:
        graph: The graph to load into; it must have the stored neighbourhoods and identifier dimension.
        observation_key: Input observation key of the rebuilt Selector.
        node_key: Output node key.
        probs_key: Output node-probabilities key.

    Returns:
        The Selector with the trained encoder and identifiers.

    Raises:
        ValueError: Not a Selector checkpoint, or ``graph`` differs from the stored graph.
    """
    checkpoint = load_selector_checkpoint(path)
    stored = checkpoint["graph"]
    if graph is None:
        graph = ConfigurationGraph(stored["neighbours"], identifier_dim=stored["identifier_dim"],
                                   names=stored["names"], goal_code_mode=stored["goal_code_mode"])
    else:
        neighbours = [graph.neighbours_of(node) for node in range(graph.num_nodes)]
        if neighbours != stored["neighbours"] or graph.identifier_dim != stored["identifier_dim"]:
            raise ValueError(
                f"load_selector: the graph (neighbours {neighbours}, identifier_dim {graph.identifier_dim}) differs "
                f"from the checkpoint's (neighbours {stored['neighbours']}, identifier_dim {stored['identifier_dim']})."
            )
    encoder = checkpoint["encoder"]
    selector = AttentionSelector(graph, encoder["obs_dim"], num_cells=encoder["num_cells"], depth=encoder["depth"],
                                 observation_key=observation_key, node_key=node_key, probs_key=probs_key)
    selector.to(graph.identifiers.device)
    selector.load_state_dict(checkpoint["state_dict"])
    return selector
