"""A scripted RodManipulator controller: squeeze grasp, turn, and one reconfiguration by the authors' code's expert
option.

Not the authors' code's: the scripted internal agents of the simulator's checks (docs/envs/rod_manipulator.md,
"Limitations"), kept as one batched module so that the measurement recipe
(``recipes/studies/measure_rod_single_grasp.py``) and the learners' demonstration warm-up
(``--collector.warmup demonstrator``) play the same script.

Per environment the script runs four phases:

0. the checks' squeeze grasp (``experts.SQUEEZE_GRASP``, eight actions);
1. the turn: each action commands both fingers' lower ends to the points of a circle of radius ``radius`` about the
   observed bar centre, at the bar angle plus ``lead`` (at most ``GOAL_LEAD`` past the goal, so that the bar stops
   there), finger 1 opposite finger 0, the bases at -30 mm;
2. once tot_ang passes ``release`` and the goal lies beyond ``regrasp_above``: the reconfiguration, the authors' code's
   expert option of the node held, toward the goal (``regrasp_by="expert"``), or ``LIFT`` then the squeeze grasp
   again from the air (``"squeeze"``);
3. the turn again, the bar angle less 180 degrees (the fingers hold the other faces).

:class:`ScriptedTurn` is the turn alone, with the faces held read from the observation instead of the phase: the
graph's internal agent ``--internal turn``, so that the graph agent's Evaluator learns when to approach and when to
reconfigure by the expert options; :class:`ReconfigureOnce` is the hand-set rule such an Evaluator is measured
against.

The turn's commands come from a linear map of the squeeze pose (finger 0's mid roll r and pitch p, the tip leaning
back by ``LEAN``) to its tip position in free space, x = 20 - k_x p, y = k_y r + y_0 [mm] (:func:`fit_tip_map`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cgraph_trl.modules.evaluator import EvaluatorRule

from .experts import CENTRED_PITCH, EXPERT_HOLD, SQUEEZE_GRASP, direction, expert_table, squeeze_action
from .mdp import OBSERVATION_DIM, XY_SCALE, fingers_lifted

__all__ = ["BASE", "GOAL_LEAD", "LEAN", "LIFT", "TIP_MAP", "GraspAndTurn", "ReconfigureOnce", "ScriptedTurn",
           "fit_tip_map", "held_faces", "make_demonstrator", "make_turn_agent", "turn_action", "turn_toward_goal"]

LEAN = 0.2
"""Tip roll back past vertical of the squeeze pose (as in ``SQUEEZE_GRASP``'s closing actions)."""
BASE = 0.5
"""Base action of the turn: -30 mm, the grasp's height."""
GOAL_LEAD = 20.0
"""The turn leads the bar by at most this much [deg] past the goal (the bar lags the fingers' target by about
that much), so that it stops there."""
LIFT = (squeeze_action(0.33, 0.0, CENTRED_PITCH, lean=LEAN), squeeze_action(0.33, -1.0, CENTRED_PITCH, lean=LEAN))
"""Back to the grasp's closed pose while the bases rise to -20 mm, then 0 mm: the one way of letting go after a turn
that leaves the bar in place besides the expert option (opening the fingers at the bar releases the couple the turn
built up and flings it, docs/envs/rod_manipulator.md#limitations)."""
TIP_MAP = {"k_x": 42.79046430541522, "k_y": 43.67895559407773, "y_0": -5.483715068548922}
""":func:`fit_tip_map`'s result at the default solver settings (``docs/bench/rod_manipulator_single_grasp.json``):
the demonstrator's map, so that building one costs no simulation."""
DEMONSTRATION = {"lead": 75.0, "radius": 21.0, "release": 130.0, "near_goal_lead": (90.0, 40.0)}
"""The demonstrator's turn: the lead [deg] and radius [mm] of the largest single-grasp rotation, a release angle
[deg] at which that setting solved the 280-degree goal after one reconfiguration, and a goal lead [deg] toward goals
below 90 degrees (searched at the default solver settings; the search and its figures:
``docs/envs/rod_manipulator.md#scripted-controller-and-demonstrator``)."""
SINGLE_GRASP_REACH = 200.0
"""Goals [deg] above this are out of one grasp's reach (the single-grasp limit less the bar's lag, at the default
solver settings): the demonstrator reconfigures for them and turns straight to the others."""


def fit_tip_map(num_rolls: int = 5, num_pitches: int = 4) -> dict[str, float]:
    """Fits x = 20 - k_x p, y = k_y r + y_0 [mm] of finger 0's tip effector to squeeze poses (mid roll r, pitch p,
    lean ``LEAN``, bases at -30 mm) in free space, the bar moved 500 mm away; pitches >= 0.3 are left out (the fingers
    meet at the centre there)."""
    import numpy as np

    from .env import RodManipulatorEnv

    rolls, pitches = np.linspace(-0.2, 0.6, num_rolls), np.linspace(-0.6, 0.2, num_pitches)
    grid = [(r, p) for r in rolls for p in pitches]
    env = RodManipulatorEnv(len(grid), seed=0, max_episode_steps=100)
    env.reset_tensors(goal=torch.full((len(grid),), 90.0))
    env.sim.place_bar(np.tile([500.0, 0.0, -142.5], (len(grid), 1)), np.zeros(len(grid)))
    action = torch.tensor([squeeze_action(r, BASE, p, lean=LEAN) for r, p in grid], dtype=torch.float32)
    for _ in range(6):
        out = env.step_tensors(action)
    tip = out["observation"][:, 0:2].double().numpy() * XY_SCALE
    r, p = np.array(grid).T
    k_x = float(np.linalg.lstsq(-p[:, None], tip[:, 0] - 20.0, rcond=None)[0][0])
    (k_y, y_0), *_ = np.linalg.lstsq(np.stack([r, np.ones_like(r)], -1), tip[:, 1], rcond=None)
    residual = np.abs(np.stack([20.0 - k_x * p, k_y * r + y_0], -1) - tip).max()
    return {"k_x": k_x, "k_y": float(k_y), "y_0": float(y_0), "max_residual_mm": float(residual)}


def turn_action(centre: torch.Tensor, angle: torch.Tensor, radius: torch.Tensor, tip_map: dict) -> torch.Tensor:
    """Commands that put finger 0's lower end at centre + radius (sin a, cos a) and finger 1's at the opposite point
    (the bar's +y face turned clockwise by a), bases at -30 mm. ``angle`` [rad], ``centre`` [N, 2] [mm]."""
    k_x, k_y, y_0 = tip_map["k_x"], tip_map["k_y"], tip_map["y_0"]
    offset = radius[:, None] * torch.stack([torch.sin(angle), torch.cos(angle)], -1)
    columns = []
    for target in (centre + offset, -(centre - offset)):  # finger 1's target, seen through the mirror of its pose
        pitch, roll = (20.0 - target[:, 0]) / k_x, (target[:, 1] - y_0) / k_y
        columns.append((roll, pitch))
    (r0, p0), (r1, p1) = columns
    action = torch.stack([-r0 - LEAN, -p0, r0, p0, r1 + LEAN, p1, -r1, -p1, torch.full_like(r0, BASE)], -1)
    return action.clamp(-1.0, 1.0).float()


def _register_settings(module: torch.nn.Module, **settings: float | torch.Tensor) -> None:
    """Checks that each setting is finite and keeps it as a float64 non-persistent buffer (it moves with the module)."""
    for name, value in settings.items():
        if not bool(torch.isfinite(torch.as_tensor(value)).all()):
            raise ValueError(f"{name} must be finite, got {value!r}")
        module.register_buffer(name, torch.as_tensor(value, dtype=torch.float64), persistent=False)


def _checked_observation(module: str, tensordict: TensorDictBase) -> torch.Tensor:
    """The ``observation`` entry [N, 23], or a ValueError naming the module and the shape it got."""
    observation = tensordict.get("observation")
    if observation.ndim != 2 or observation.shape[-1] != OBSERVATION_DIM:
        raise ValueError(f"{module} expects observations [N, {OBSERVATION_DIM}], got {list(observation.shape)}")
    return observation


def turn_toward_goal(state: torch.Tensor, half_turns: torch.Tensor, lead: torch.Tensor, radius: torch.Tensor,
                     near_goal_lead: tuple[float, float], tip_map: dict, *, settle: bool = False) -> torch.Tensor:
    """The turn's commands [N, 9] from observations ``state`` [N, 23] (float64): the fingers at tot_ang less
    ``half_turns`` [deg] plus the lead, at most the goal lead past the goal (``near_goal_lead``: (below, lead), the
    goal lead toward goals below ``below``; ``GOAL_LEAD`` for the others). Past the goal the fingers keep that lead
    ahead of the bar, or with ``settle`` come back toward the goal (the lead shrinks, then turns negative)."""
    angle, goal = state[:, 21], state[:, 22]
    below, near_lead = near_goal_lead
    goal_lead = torch.where(goal < below, near_lead, GOAL_LEAD)
    to_goal = goal - angle if settle else (goal - angle).clamp(min=0.0)
    target_lead = torch.minimum(lead, to_goal + goal_lead)
    return turn_action(state[:, 18:20] * XY_SCALE, torch.deg2rad(angle - half_turns + target_lead), radius, tip_map)


def held_faces(state: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
    """Which faces finger 0 holds, read from the observation [N, 23] (float64): 0 where its lower end stands within
    90 degrees of the bar's +y face turned by tot_ang (the turn's ``angle - half_turns``), else 180 [deg] [N]. The
    window is centred half a ``lead`` ahead of the face, where the turn holds the finger."""
    angle = state[:, 21]
    offset = (state[:, 0:2] - state[:, 18:20]) * XY_SCALE
    bearing = torch.rad2deg(torch.atan2(offset[:, 0], offset[:, 1]))  # the convention of turn_action: (sin, cos)
    ahead = torch.remainder(bearing - angle - lead / 2 + 180.0, 360.0) - 180.0
    return torch.where(ahead.abs() > 90.0, 180.0, 0.0).double()


class ScriptedTurn(TensorDictModuleBase):
    """The script's turn alone, as an internal agent for every node of the graph: reads ``observation`` [N, 23],
    writes ``action`` [N, 9], keeps no state (the faces held come from :func:`held_faces`).

    Where the fingers stand beside the bar it turns it toward the goal and settles there (past the goal the fingers
    come back to it: an agent that cannot tell how many actions are left must not overshoot small goals). Where both
    are lifted clear of it (:func:`mdp.fingers_lifted`: at rest, after a lift) it holds the rest pose, straight
    fingers at the top: the turn's lowered fingers would land on the bar's top face and press it into the floor. So
    staying in node 0 waits, and the Evaluator must choose the approach option to make contact, and the
    reconfiguration option in a turned grasp, which is what the graph agent then learns.

    Args:
        lead: Turn lead [deg], a float or one per environment [N].
        radius: Radius [mm] of the commanded circle, float or [N].

    Keyword Args:
        near_goal_lead: As :class:`GraspAndTurn`'s.
        tip_map: The squeeze pose's tip map (default ``TIP_MAP``).
    """

    def __init__(self, lead: float | torch.Tensor, radius: float | torch.Tensor, *,
                 near_goal_lead: tuple[float, float] | None = None, tip_map: dict | None = None) -> None:
        super().__init__()
        _register_settings(self, lead=lead, radius=radius)
        self.near_goal_lead = (0.0, GOAL_LEAD) if near_goal_lead is None else tuple(map(float, near_goal_lead))
        self.tip_map = dict(tip_map or TIP_MAP)
        self.in_keys, self.out_keys = ["observation"], ["action"]
        self.register_buffer("rest", torch.tensor([0.0] * 8 + [-1.0]), persistent=False)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = _checked_observation("ScriptedTurn", tensordict)
        n, state = observation.shape[0], observation.double()
        lead, radius = self.lead.expand(n), self.radius.expand(n)
        action = turn_toward_goal(state, held_faces(state, lead), lead, radius, self.near_goal_lead, self.tip_map,
                                  settle=True)
        action = torch.where(fingers_lifted(observation)[:, None], self.rest, action)
        tensordict.set("action", action)
        return tensordict


class ReconfigureOnce(EvaluatorRule):
    """A rule in the Evaluator's place, the hand-set baseline for a learned one: from node 0 take the approach
    option; from a node whose edge reconfigures (1 and 3) take it where the goal lies beyond ``regrasp_above`` and
    tot_ang is between ``release`` and ``regrasp_above`` (so a second grasp that reads node 3 again past it keeps
    turning); elsewhere stay.

    Args:
        neighbour_index: The graph's slots [num_nodes, max_degree] (``ConfigurationGraph.neighbour_index``); slot 0
            is the node itself, slot 1 its edge out where it has one.
        neighbour_mask: Its real slots [num_nodes, max_degree].
        release: tot_ang [deg] from which a turned grasp is reconfigured.
        regrasp_above: Goals [deg] above this are reconfigured for (default: one grasp's reach).
    """

    def __init__(self, neighbour_index: torch.Tensor, neighbour_mask: torch.Tensor, release: float, *,
                 regrasp_above: float = SINGLE_GRASP_REACH) -> None:
        super().__init__(neighbour_index, neighbour_mask)
        if not regrasp_above > release:
            raise ValueError(f"release ({release}) must lie below regrasp_above ({regrasp_above})")
        self.release, self.regrasp_above = float(release), float(regrasp_above)

    def choose(self, node: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        angle, goal = observation[:, 21], observation[:, 22]
        turned = (angle >= self.release) & (angle < self.regrasp_above) & (goal > self.regrasp_above)
        return (self.neighbour_mask[node, 1] & ((node == 0) | turned)).long()


class GraspAndTurn(TensorDictModuleBase):
    """The script of the module docstring for N environments at once, as a policy: reads ``observation`` [N, 23],
    ``contact`` [N] (the node, at the release) and ``is_init`` [N, 1] (a new episode restarts the script), writes
    ``action`` [N, 9] and ``("script", "phase")`` [N] (the phase of the action written).

    The script's progress (phase, actions in it, the regrasp's actions) lives in the module, one row per
    environment, so one instance follows one batch of environments; a batch of another size restarts it.

    Args:
        lead: Turn lead [deg], a float or one per environment [N].
        radius: Radius [mm] of the commanded circle, float or [N].
        release: tot_ang [deg] past which the first grasp lets go, float or [N].

    Keyword Args:
        regrasp_by: ``"expert"`` (the authors' code's expert option of the node held) or ``"squeeze"``.
        regrasp_above: The script reconfigures only toward goals above this [deg] (0: always, once past release).
        near_goal_lead: ``(below, lead)``: toward goals below ``below`` [deg] the turn leads the bar by at most
            ``lead`` [deg] past the goal instead of ``GOAL_LEAD``; None: ``GOAL_LEAD`` for every goal.
        tip_map: The squeeze pose's tip map (:func:`fit_tip_map`; default ``TIP_MAP``).
    """

    def __init__(self, lead: float | torch.Tensor, radius: float | torch.Tensor, release: float | torch.Tensor, *,
                 regrasp_by: str = "expert", regrasp_above: float = 0.0,
                 near_goal_lead: tuple[float, float] | None = None, tip_map: dict | None = None) -> None:
        super().__init__()
        if regrasp_by not in ("expert", "squeeze"):
            raise ValueError(f"regrasp_by must be 'expert' or 'squeeze', got {regrasp_by!r}")
        _register_settings(self, lead=lead, radius=radius, release=release)
        self.regrasp_by, self.regrasp_above = regrasp_by, float(regrasp_above)
        self.near_goal_lead = (0.0, GOAL_LEAD) if near_goal_lead is None else tuple(map(float, near_goal_lead))
        self.tip_map = dict(tip_map or TIP_MAP)
        self.in_keys = ["observation", "contact", "is_init"]
        self.out_keys = ["action", ("script", "phase")]
        self.register_buffer("grasp", torch.tensor(SQUEEZE_GRASP, dtype=torch.float32), persistent=False)
        self.register_buffer("expert", expert_table().repeat_interleave(EXPERT_HOLD, 2), persistent=False)
        self.register_buffer("lift_regrasp", torch.tensor(LIFT + SQUEEZE_GRASP, dtype=torch.float32), persistent=False)
        self._phase = self._phase_step = self._regrasp = None

    def _regrasp_sequence(self, node: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        """The reconfiguration's actions [N, L, 9] from the nodes held at the release [N]."""
        if self.regrasp_by == "expert":
            return self.expert[node, direction(observation)]
        return self.lift_regrasp.expand(len(node), -1, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = _checked_observation("GraspAndTurn", tensordict)
        n, device = observation.shape[0], observation.device
        node = tensordict.get("contact").reshape(n).long()
        if self._phase is None or len(self._phase) != n or self._phase.device != device:
            self._phase = torch.zeros(n, dtype=torch.long, device=device)
            self._phase_step = torch.zeros(n, dtype=torch.long, device=device)
            self._regrasp = self._regrasp_sequence(node, observation).clone()
            restart = torch.ones(n, dtype=torch.bool, device=device)
        else:
            restart = tensordict.get("is_init", torch.zeros(n, 1, dtype=torch.bool, device=device)).reshape(n).bool()
        phase, phase_step = torch.where(restart, 0, self._phase), torch.where(restart, 0, self._phase_step)
        lead, radius, release = (value.expand(n) for value in (self.lead, self.radius, self.release))
        state = observation.double()
        angle, goal = state[:, 21], state[:, 22]

        # phase changes, read on the state the last action led to
        grasp_done = ((phase == 0) & (phase_step >= len(self.grasp))) | (
            (phase == 2) & (phase_step >= self._regrasp.shape[1]))
        released = (phase == 1) & (angle >= release) & (goal > self.regrasp_above)
        self._regrasp = torch.where(released[:, None, None], self._regrasp_sequence(node, observation), self._regrasp)
        advance = grasp_done | released
        phase, phase_step = torch.where(advance, phase + 1, phase), torch.where(advance, 0, phase_step)

        half_turns = (phase == 3).double() * 180.0  # after the regrasp the fingers hold the other faces
        turn = turn_toward_goal(state, half_turns, lead, radius, self.near_goal_lead, self.tip_map)
        rows = torch.arange(n, device=device)
        scripted = torch.where((phase == 0)[:, None], self.grasp[phase_step.clamp(max=len(self.grasp) - 1)],
                               self._regrasp[rows, phase_step.clamp(max=self._regrasp.shape[1] - 1)])
        action = torch.where(((phase == 0) | (phase == 2))[:, None], scripted, turn)
        self._phase, self._phase_step = phase, phase_step + 1
        tensordict.set("action", action)
        tensordict.set(("script", "phase"), phase)
        return tensordict


def make_turn_agent(env) -> ScriptedTurn:
    """The demonstrator's turn as the graph's internal agent (``--internal turn``), with ``GOAL_LEAD`` toward every
    goal: after the approach option the bar follows the fingers closely (the demonstrator's 40 degrees toward small
    goals, set for its squeeze grasp, overshoots them there; docs/envs/rod_manipulator.md)."""
    return ScriptedTurn(DEMONSTRATION["lead"], DEMONSTRATION["radius"]).to(env.device)


def make_demonstrator(env) -> GraspAndTurn:
    """The task's demonstrator (``DEMONSTRATION``'s turn; a reconfiguration toward goals beyond one grasp)."""
    return GraspAndTurn(**DEMONSTRATION, regrasp_above=SINGLE_GRASP_REACH).to(env.device)
