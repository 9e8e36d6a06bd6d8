"""The recipe layer: what the recipes of ``recipes/`` share around the kit, one module each.

- :mod:`~cgraph_trl.experiments.config`: the config groups (``EnvConfig``, ``CollectorConfig``, ...), their
  defaults and the command-line entry points ``run_cli`` / ``run_subcommand_cli`` (one-line errors).
- :mod:`~cgraph_trl.experiments.run_folder`: ``runs/<recipe>/<timestamp>/`` with its ``config.json``,
  ``summary.json`` and learning-curve PNGs; reopening one to resume.
- :mod:`~cgraph_trl.experiments.training`: the steps every training recipe shares (the task from the recipe's
  registry, its environments, the trainer and its logger, training under a progress bar, a recorded episode).
- :mod:`~cgraph_trl.experiments.graph_agent`: the graph agent of a graph run (its config, the graph, Selector, agent
  kinds and controller), built once for ``recipes/train_graph.py``, which trains it, and ``recipes/evaluate.py``,
  which rebuilds it from a saved run; the transfer experiment.
- :mod:`~cgraph_trl.experiments.runner`: many recipe command lines on Ray or a local pool, resumed when a worker dies.
- :mod:`~cgraph_trl.experiments.methods`: the comparison's methods, each a recipe and its flags (the kit's
  rows, and a task's own).
- :mod:`~cgraph_trl.experiments.bench`: the benchmarks' synthetic inputs and timing.
- :mod:`~cgraph_trl.experiments.extras`: the optional dependencies (``[ray]``, ``[sb3]``) and the error naming the
  one to install.

It depends on the kit's core (``cgraph_trl.*`` outside this package), never the other way round, and, like the
core, names no environment: the recipes pass the task in.
"""
