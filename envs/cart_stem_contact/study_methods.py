"""The CartStemContact studies' rows of ``recipes/compare.py`` (:attr:`cgraph_trl.task.GraphTask.methods`): the
update ratio, the learning rate, critic layer norm and the Evaluator rule's warm-up, each with its page of
docs/studies/."""

from __future__ import annotations

from cgraph_trl.task import Method

GRAPH = "recipes/train_graph.py"
UPF1 = ("--optim.updates-per-frame", "1")
"""One gradient step per env step per agent (SB3's ratio; the paper's is 1/6)."""
UPF1_FLAGS = ("--internal", "sac", "--external", "sac", *UPF1)
"""Every agent learned, one gradient step per env step per agent."""
RULE_FLAGS = ("--collector.warmup", "rule", "--collector.warmup-frames", "9600")
"""9,600 warm-up env steps (1,200 actions per training env), the task's Evaluator rule choosing in half its
environments."""
UPDATE_RATIO = "cart_update_ratio_cpu.md"

STUDY_METHODS = (
    Method("graph-upf1", GRAPH, UPF1_FLAGS, "graph (SAC internal, 1 update per env step)", "graph",
           study=UPDATE_RATIO),
    Method("graph-upf1-lr3e-4", GRAPH, (*UPF1_FLAGS, "--optim.lr", "3e-4"),
           "graph (SAC internal, 1 update per env step, lr 3e-4)", "graph", study=UPDATE_RATIO),
    Method("graph-upf1-lr3e-4-ln", GRAPH, (*UPF1_FLAGS, "--optim.lr", "3e-4", "--network.critic-layer-norm"),
           "graph (SAC internal, 1 update per env step, lr 3e-4, critic layer norm)", "graph",
           study="cart_critic_layer_norm.md"),
    Method("graph-upf1-rule-warmup", GRAPH, (*UPF1_FLAGS, *RULE_FLAGS),
           "graph (SAC internal, 1 update per env step, rule warm-up)", "graph", evaluator_rule=True,
           study="cart_free_goals.md"),
    Method("graph-qp-upf1", GRAPH, ("--internal", "qp", *UPF1), "graph + QP (1 update per env step)", "graph",
           ("internal", "qp"), study=UPDATE_RATIO),
)
"""One row per method, with the page of docs/studies/ it belongs to."""
