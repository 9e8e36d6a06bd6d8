"""The RodManipulator studies' rows of ``recipes/compare.py`` (:attr:`cgraph_trl.task.GraphTask.methods`): the SAC
baseline without the distance term, the learned Evaluators over the scripted turn (their policy, critics and
warm-up) and the demonstrator's warm-up, each with its page of docs/studies/."""

from __future__ import annotations

from cgraph_trl.task import Method

GRAPH, SAC = "recipes/train_graph.py", "recipes/train_sac.py"
WARMUP_FRAMES = 9_600
"""Warm-up env steps: 1,200 actions per training env (8), 40 or more episodes each."""
DEMO_FLAGS = ("--collector.warmup", "demonstrator", "--collector.warmup-frames", str(WARMUP_FRAMES))
"""The warm-up played by the task's demonstrator."""
EXPLORE_FLAGS = ("--collector.warmup", "agents", "--collector.warmup-frames", str(WARMUP_FRAMES))
"""The same warm-up length played by the agents with a random Evaluator, whose transitions are stored."""
RULE_FLAGS = ("--collector.warmup", "rule", "--collector.warmup-frames", str(WARMUP_FRAMES))
"""The same warm-up length, the task's Evaluator rule choosing in half its environments."""
CATEGORICAL = ("--evaluator.policy", "categorical")
"""Evaluators that sample their choice by discrete SAC."""
UPF1 = ("--optim.updates-per-frame", "1")
"""One gradient step per env step per agent (SB3's ratio; the paper's is 1/6)."""
TURN_FLAGS = ("--internal", "turn", "--external", "expert", *UPF1, *EXPLORE_FLAGS)
"""The learned Evaluators over the task's scripted turn and expert options, after the random-Evaluator warm-up."""
TURN_RULE_FLAGS = ("--internal", "turn", "--external", "expert", *UPF1, *CATEGORICAL, *RULE_FLAGS)
"""Those, categorical, after the rule's warm-up."""
TURN, EXPERT = ("internal", "turn"), ("external", "expert")
CRITICS, RULE_HUBER, DEMOS = "rod_critics.md", "rod_rule_warmup_huber.md", "rod_demonstrations.md"

STUDY_METHODS = (
    Method("sac-no-distance", SAC, ("--preset", "same-settings", "--env.options", "distance_term=false"),
           "SAC (no distance term)", "sac", ("env_option", "distance_term"), study="rod_sac_baselines.md"),
    # the Evaluators over the scripted turn, their policy, critics and warm-up
    Method("graph-turn", GRAPH, TURN_FLAGS, "graph + scripted turn", "graph", TURN,
           study="rod_evaluators_scripted_turn.md"),
    Method("graph-turn-categorical", GRAPH, (*TURN_FLAGS, *CATEGORICAL),
           "graph + scripted turn (categorical Evaluators)", "graph", TURN, study="rod_categorical_evaluators.md"),
    Method("graph-turn-categorical-clipped", GRAPH,
           (*TURN_FLAGS, *CATEGORICAL, "--env.options", "clip_angle_reward=true"),
           "graph + scripted turn (categorical Evaluators, clipped reward)", "graph",
           ("env_option", "clip_angle_reward"), study=CRITICS),
    Method("graph-turn-categorical-smdp", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--option-discount", "smdp"),
           "graph + scripted turn (categorical Evaluators, SMDP discount)", "graph", TURN, study=CRITICS),
    Method("graph-turn-categorical-twin-mean", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--evaluator.target-twins", "mean"),
           "graph + scripted turn (categorical Evaluators, twin-mean target)", "graph", TURN, study=CRITICS),
    Method("graph-turn-categorical-huber", GRAPH, (*TURN_FLAGS, *CATEGORICAL, "--evaluator.critic-loss", "huber"),
           "graph + scripted turn (categorical Evaluators, Huber critics)", "graph", TURN, study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup", GRAPH, TURN_RULE_FLAGS,
           "graph + scripted turn (categorical Evaluators, rule warm-up)", "graph", TURN, evaluator_rule=True,
           study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup-huber", GRAPH, (*TURN_RULE_FLAGS, "--evaluator.critic-loss", "huber"),
           "graph + scripted turn (categorical Evaluators, rule warm-up, Huber critics)", "graph", TURN,
           evaluator_rule=True, study=RULE_HUBER),
    Method("graph-turn-categorical-rule-warmup-slow-critic", GRAPH, (*TURN_RULE_FLAGS, "--evaluator.critic-lr", "3e-5"),
           "graph + scripted turn (categorical Evaluators, rule warm-up, critic lr 3e-5)", "graph", TURN,
           evaluator_rule=True, study=RULE_HUBER),
    Method("graph-expert-categorical-rule-warmup-huber", GRAPH,
           ("--external", "expert", *UPF1, *CATEGORICAL, *RULE_FLAGS, "--evaluator.critic-loss", "huber"),
           "graph + expert (SAC internal, categorical Evaluators, rule warm-up, Huber critics)", "graph", EXPERT,
           evaluator_rule=True, study=RULE_HUBER),
    # the demonstrator's warm-up
    Method("sac-sb3-defaults-demo", SAC, ("--preset", "sb3-defaults", *DEMO_FLAGS),
           "SAC (SB3 defaults, demonstrations)", "sac", demonstrator=True, study=DEMOS),
    Method("graph-expert-demo", GRAPH, ("--external", "expert", *DEMO_FLAGS), "graph + expert (demonstrations)",
           "graph", EXPERT, demonstrator=True, study=DEMOS),
)
"""One row per method, with the page of docs/studies/ it belongs to."""
