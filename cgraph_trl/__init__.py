"""cgraph-trl: learning control of soft robots through graphs of contact-configuration spaces (a TorchRL kit).

The public API, in the order a recipe uses it (docs/architecture.md): a :class:`GraphTask` describes an environment;
a :class:`ConfigurationGraph` holds its nodes; Selectors, Evaluators and agents are tensordict modules that a
:class:`HierarchicalController` runs for N environments at once; the :class:`TransitionRouter` and
:class:`NodeReplayBuffers` feed the stacked losses; the :class:`GraphTrainer` runs collection, updates, evaluation and
checkpoints.

Example:
    >>> from cgraph_trl import ConfigurationGraph
    >>> ConfigurationGraph([[0, 1], [0, 1, 2], [1, 2]], identifier_dim=8).num_nodes
    3
"""

from __future__ import annotations

from cgraph_trl.agents import AgentKind, SACSettings, make_sac_agent_kind
from cgraph_trl.data.buffers import NodeReplayBuffers
from cgraph_trl.data.router import TransitionRouter
from cgraph_trl.data.selector_data import collect_labelled_states, load_selector, save_selector
from cgraph_trl.errors import CheckpointError, ConfigError
from cgraph_trl.evaluation import EvaluationRecord, evaluate_controller, rollout, steps_to_solve
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger
from cgraph_trl.modules.controller import HierarchicalController
from cgraph_trl.modules.evaluator import EvaluatorPolicy
from cgraph_trl.modules.expert import ExpertTrajectoryAgent
from cgraph_trl.modules.qp import QPInternalAgent
from cgraph_trl.modules.sac import GoalConditionedSACPolicy, NodeSACPolicy
from cgraph_trl.modules.selector import AttentionSelector, BlockSelector, LabelSelector, RuleSelector
from cgraph_trl.objectives.capture import CudaGraphUpdater
from cgraph_trl.objectives.sac import StackedSACLoss, StackedSACUpdater
from cgraph_trl.objectives.selector import SelectorLoss, train_selector
from cgraph_trl.task import AgentOffer, GraphTask, HeldSignExploration, RecipeDefaults, UniformExploration, env_sizes
from cgraph_trl.trainer import GraphTrainer, TrainerConfig, seed_everything

__version__ = "0.2.0"
__all__ = [
    "AgentKind",
    "AgentOffer",
    "AttentionSelector",
    "BlockSelector",
    "CheckpointError",
    "ConfigError",
    "ConfigurationGraph",
    "CudaGraphUpdater",
    "EvaluationRecord",
    "EvaluatorPolicy",
    "ExpertTrajectoryAgent",
    "GoalConditionedSACPolicy",
    "GraphTask",
    "GraphTrainer",
    "HeldSignExploration",
    "HierarchicalController",
    "LabelSelector",
    "NodeReplayBuffers",
    "NodeSACPolicy",
    "QPInternalAgent",
    "RecipeDefaults",
    "RuleSelector",
    "SACSettings",
    "SelectorLoss",
    "StackedSACLoss",
    "StackedSACUpdater",
    "TrainerConfig",
    "TrainingLogger",
    "TransitionRouter",
    "UniformExploration",
    "__version__",
    "collect_labelled_states",
    "env_sizes",
    "evaluate_controller",
    "load_selector",
    "make_sac_agent_kind",
    "rollout",
    "save_selector",
    "seed_everything",
    "steps_to_solve",
    "train_selector",
]
