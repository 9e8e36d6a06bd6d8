"""Convergence of RodManipulator's contact-rich motion in the solver's time step and accuracy
(backs ``docs/envs/rod_manipulator.md#convergence``).

Six action sequences from a reset, each played by ``--jitter-worlds`` worlds whose eight frame-angle actions differ by
uniform noise of ``--jitter`` (world 0 unshifted), all sequences batched in one simulator per solver setting:
- ``grasp_turn``: the checks' squeeze grasp and turn (``experts.SQUEEZE_GRASP`` + ``experts.SQUEEZE_TURN``);
- ``expert_after_grasp``, ``expert_after_turn``, ``expert_after_approach``: the reference's expert option (its
  waypoints, each held ``experts.EXPERT_HOLD`` actions) from three grasped states: after the squeeze grasp (node 1's
  row, direction +1), after the grasp and turn (node 1's row, direction -1), after the reference's approach option
  from rest (the approach rows, direction +1);
- ``grasp_turn_back``: the squeeze grasp, then the turn the other way (the fingers swing back past centre);
- ``grasp_turn_release``: the squeeze grasp and turn, then the fingers open and lift.
Each sequence ends with ``--hold`` actions that repeat its last one, so the final state is at rest.

Per setting ``SxI`` (S substeps of ``action_time / S`` = 0.1 s / S each, I iterations) it prints and stores, per
sequence: world 0's final bar angle [deg] and centre [mm], the spread of the final angle over the jitter worlds, the
diverged worlds and the deepest finger-bar, finger-finger and bar-floor penetrations over the run; then each
setting's largest difference to the reference setting (``--reference``) over the sequences.

``--presses`` plays instead a gentle press (every sign combination of small mid-frame rolls and pitches, the bases
lowered onto the bar) per setting and counts the diverged worlds; ``--random-worlds N`` plays uniform random actions
in N worlds and counts the diverged worlds and the deepest penetrations.

Run:
    OMP_NUM_THREADS=1 python recipes/studies/rod_convergence.py --settings 10x5 20x20 40x80 --output study.json
    OMP_NUM_THREADS=1 python recipes/studies/rod_convergence.py --presses --settings 10x5 100x40
    python recipes/studies/rod_convergence.py --device cuda:0 --random-worlds 4096 --settings 10x5 100x40
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)
from cgraph_envs.rod_manipulator.experts import (  # noqa: E402
    CENTRED_PITCH,
    EXPERT_HOLD,
    SQUEEZE_GRASP,
    SQUEEZE_TURN,
    expert_table,
    squeeze_action,
)
from cgraph_envs.rod_manipulator.sim import RodManipulatorParams  # noqa: E402


def expert(node: int, direction: int) -> list[list[float]]:
    """The reference's expert option from ``node`` in ``direction`` (0: +1, 1: -1), waypoints held EXPERT_HOLD."""
    waypoints = expert_table()[node, direction].tolist()
    return [waypoint for waypoint in waypoints for _ in range(EXPERT_HOLD)]


RELEASE = [squeeze_action(0.7, 0.5, CENTRED_PITCH)] * 2 + [squeeze_action(0.7, -1.0, CENTRED_PITCH)] * 2
TURN_BACK = [squeeze_action(0.33, 0.5, CENTRED_PITCH - swing, lean=0.2) for swing in (0.1, 0.2, 0.3)]

SEQUENCES: dict[str, list[list[float]]] = {
    "grasp_turn": [*SQUEEZE_GRASP, *SQUEEZE_TURN],
    "expert_after_grasp": [*SQUEEZE_GRASP, *expert(1, 0)],
    "expert_after_turn": [*SQUEEZE_GRASP, *SQUEEZE_TURN, *expert(1, 1)],
    "expert_after_approach": [*expert(0, 0), *expert(4, 0)],
    "grasp_turn_back": [*SQUEEZE_GRASP, *TURN_BACK],
    "grasp_turn_release": [*SQUEEZE_GRASP, *SQUEEZE_TURN, *RELEASE],
}
"""The study's action sequences (normalised actions, 9 entries each), by name."""


@dataclass
class Config:
    settings: list[str] = field(default_factory=lambda: ["10x5", "20x20", "40x80"])
    """solver settings as [ENGINE:]SUBSTEPSxITERATIONS[@TOLERANCE] (the time step is 0.1 s / SUBSTEPS; engine vbd
    or mujoco: ``RodManipulatorParams.from_setting``)"""
    reference: str | None = None
    """setting the others are compared with (default: the last of --settings)"""
    jitter: float = 1e-6
    """scale of the uniform action noise of worlds 1.. of each sequence (normalised actions)"""
    jitter_worlds: int = 4
    """worlds per sequence (world 0 unshifted)"""
    hold: int = 4
    """actions that repeat each sequence's last action at its end"""
    sequences: list[str] = field(default_factory=lambda: list(SEQUENCES))
    """which sequences to play"""
    presses: bool = False
    """instead, per setting: the gentle presses (``gentle_presses``), their diverged worlds and deepest finger-bar
    penetration"""
    random_worlds: int = 0
    """instead (if > 0), per setting: this many worlds of uniform random actions (``random_actions``)"""
    random_steps: int = 30
    """actions of the random-action run"""
    device: str = "cpu"
    """device of the simulator"""
    output: Path | None = None
    """JSON file for the per-setting, per-sequence results"""


def batched_actions(names: list[str], hold: int, worlds: int, jitter: float) -> torch.Tensor:
    """Actions [steps, len(names) * worlds, 9]: sequence k in worlds k * worlds .. (k + 1) * worlds - 1, the shorter
    ones padded by repeating their last action, worlds 1.. of each shifted by seeded uniform noise on entries 0-7."""
    steps = max(len(SEQUENCES[name]) for name in names) + hold
    actions = torch.empty(steps, len(names) * worlds, 9)
    for k, name in enumerate(names):
        sequence = torch.tensor(SEQUENCES[name], dtype=torch.float32)
        padded = torch.cat([sequence, sequence[-1:].expand(steps - len(sequence), 9)])
        actions[:, k * worlds:(k + 1) * worlds] = padded[:, None]
    noise = torch.rand(len(names), worlds - 1, 8, generator=torch.Generator().manual_seed(0))
    shift = torch.zeros(len(names), worlds, 9)
    shift[:, 1:, :8] = jitter * (2.0 * noise - 1.0)
    return actions + shift.reshape(1, -1, 9)


def penetrations(sim) -> np.ndarray:
    """Deepest penetration past the contact distance [mm] of each world's current contacts, by pair kind
    (finger-bar, finger-finger, bar-floor): [N, 3], zero where there is none."""
    worst = np.zeros((sim.num_envs, 3))
    for kind, depth in sim.contact_penetration().items():
        column = {"finger-bar": 0, "finger-finger": 1, "bar-floor": 2}.get(kind)
        if column is not None:
            worst[:, column] = depth
    return worst


def run_setting(setting: str, config: Config) -> dict[str, object]:
    """Plays every sequence under one setting; per sequence the final state, spread, divergence and penetration."""
    params = RodManipulatorParams.from_setting(setting)
    actions = batched_actions(config.sequences, config.hold, config.jitter_worlds, config.jitter)
    env = RodManipulatorEnv(actions.shape[1], device=config.device, params=params, seed=0,
                            max_episode_steps=actions.shape[0] + 1)
    start = time.perf_counter()
    diverged = torch.zeros(actions.shape[1], dtype=torch.bool)
    deepest = np.zeros((actions.shape[1], 3))
    angles = []
    for action in actions:
        out = env.step_tensors(action.to(env.device))
        diverged |= out["diverged"].reshape(-1).cpu()
        deepest = np.maximum(deepest, penetrations(env.sim))
        angles.append(out["bar_angle"].reshape(-1).cpu())
    seconds = time.perf_counter() - start
    centres = env.sim.bar_markers.numpy()[:, 1]
    angles = torch.stack(angles).numpy()
    worlds = config.jitter_worlds
    result: dict[str, object] = {"engine": params.engine, "substeps": params.substeps,
                                 "iterations": params.iterations, "tolerance": params.tolerance, "seconds": seconds,
                                 "env_steps_per_second": actions.shape[0] * actions.shape[1] / seconds}
    for k, name in enumerate(config.sequences):
        block = slice(k * worlds, (k + 1) * worlds)
        final = angles[-1, block]
        result[name] = {
            "final_angle": float(final[0]),
            "angles": angles[:, k * worlds].round(3).tolist(),
            "centre": centres[k * worlds].round(3).tolist(),
            "spread": float(final.max() - final.min()),
            "diverged": int(diverged[block].sum()),
            "penetration": dict(zip(("finger-bar", "finger-finger", "bar-floor"),
                                    deepest[block].max(0).round(3).tolist(), strict=True)),
        }
    return result


def gentle_presses(setting: str, config: Config) -> dict[str, object]:
    """Five actions of a gentle press from a reset, in 16 worlds: both mid frames rolled by +-0.2 and pitched by
    +-0.1 (every sign combination, tips following), the bases lowered to -30 mm onto the bar. Diverged worlds and
    the deepest finger-bar penetration [mm] over the five actions."""
    signs = torch.tensor(list(itertools.product((1.0, -1.0), repeat=4)))
    actions = torch.zeros(len(signs), 9)
    actions[:, [2, 6]], actions[:, [3, 7]], actions[:, 8] = 0.2 * signs[:, :2], 0.1 * signs[:, 2:], 0.5
    env = RodManipulatorEnv(len(signs), device=config.device, seed=0, params=RodManipulatorParams.from_setting(setting))
    diverged = torch.zeros(len(signs), dtype=torch.bool)
    deepest = np.zeros(len(signs))
    for _ in range(5):
        diverged |= env.step_tensors(actions.to(env.device))["diverged"].reshape(-1).cpu()
        deepest = np.maximum(deepest, env.sim.contact_penetration()["finger-bar"])
    return {"worlds": len(signs), "diverged": int(diverged.sum()), "finger_bar_penetration": float(deepest.max())}


def random_actions(setting: str, config: Config) -> dict[str, object]:
    """``random_steps`` uniform random actions (seed 0) in ``random_worlds`` worlds from a reset: the worlds that
    diverged and the deepest penetration [mm] of each pair kind over the run."""
    n = config.random_worlds
    env = RodManipulatorEnv(n, device=config.device, seed=0, params=RodManipulatorParams.from_setting(setting))
    generator = torch.Generator().manual_seed(0)
    diverged = torch.zeros(n, dtype=torch.bool)
    deepest: dict[str, float] = {}
    for _ in range(config.random_steps):
        action = torch.rand(n, 9, generator=generator) * 2.0 - 1.0
        diverged |= env.step_tensors(action.to(env.device))["diverged"].reshape(-1).cpu()
        for kind, depth in env.sim.contact_penetration().items():
            deepest[kind] = max(deepest.get(kind, 0.0), float(depth.max()))
    return {"worlds": n, "actions": config.random_steps, "diverged": int(diverged.sum()), "penetration": deepest}


def run_probe(name: str, probe, config: Config) -> dict[str, object]:
    """Runs ``probe(setting, config)`` per setting, prints each row and writes them under ``name``."""
    rows = {}
    for setting in config.settings:
        rows[setting] = probe(setting, config)
        print(f"{setting:>7s}: {json.dumps(rows[setting])}", flush=True)
    if config.output is not None:
        config.output.parent.mkdir(parents=True, exist_ok=True)
        config.output.write_text(json.dumps({name: rows}, indent=1))
    return rows


def main(config: Config) -> dict[str, object]:
    for setting in config.settings:
        RodManipulatorParams.from_setting(setting)
    if config.presses:
        return run_probe("presses", gentle_presses, config)
    if config.random_worlds > 0:
        return run_probe("random_actions", random_actions, config)
    unknown = sorted(set(config.sequences) - set(SEQUENCES))
    if unknown:
        raise ValueError(f"unknown sequences {unknown}; known: {list(SEQUENCES)}")
    reference = config.reference or config.settings[-1]
    settings = list(dict.fromkeys([*config.settings, reference]))
    results = {}
    for setting in settings:
        results[setting] = run_setting(setting, config)
        row = results[setting]
        print(f"{setting:>7s} ({row['seconds']:.0f} s, {row['env_steps_per_second']:.1f} env-steps/s)")
        for name in config.sequences:
            r = row[name]
            pen = r["penetration"]
            print(f"    {name:24s} angle {r['final_angle']:8.2f}  spread {r['spread']:6.2f}  centre "
                  f"({r['centre'][0]:6.1f}, {r['centre'][1]:6.1f}, {r['centre'][2]:7.1f})  diverged {r['diverged']}"
                  f"  pen. bar {pen['finger-bar']:.2f} finger {pen['finger-finger']:.2f} floor {pen['bar-floor']:.2f}")
    print(f"largest difference to {reference} over the sequences (angle [deg], centre [mm]):")
    for setting in settings:
        angle = max(abs(results[setting][n]["final_angle"] - results[reference][n]["final_angle"])
                    for n in config.sequences)
        centre = max(float(np.linalg.norm(np.subtract(results[setting][n]["centre"], results[reference][n]["centre"])))
                     for n in config.sequences)
        print(f"    {setting:>7s}: {angle:7.2f} deg  {centre:6.2f} mm")
    if config.output is not None:
        config.output.parent.mkdir(parents=True, exist_ok=True)
        config.output.write_text(json.dumps({"reference": reference, "settings": results}, indent=1))
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
