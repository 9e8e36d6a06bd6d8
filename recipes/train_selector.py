"""Train a task's attention Selector on labelled states (docs/method.md#selector-training).

States come from the task's exploration policy (CartStemContact: the authors' data script's, per 30-step episode a
random +-1 action held for 9 actions, then uniform actions), run on many environments at once; each pre-action
state is labelled with one of the task's label entries (default: the task's ``selector_label_key``, CartStemContact's
geometric rule). Exact duplicate states are dropped (so no state is in two splits), the classes are balanced and cut
into disjoint train / validation / test splits (test: 50,000 states), and the Selector (F = MLP obs -> 256^3 -> 64,
identifiers of dimension 64) is trained by cross-entropy on its attention logits. With two label entries the run
also reports how often they agree (CartStemContact: the rule ignores the 0.3 cm band where the stem touches before
the cart passes the margin).

Run:
    python recipes/train_selector.py                        # CartStemContact, 500k states, rule labels
    python recipes/train_selector.py --torch-threads 1      # the same on a small shared CPU
    python recipes/train_selector.py --label contact        # simulated contact labels
    python recipes/train_selector.py --num-states 2000 --num-envs 64 --epochs 2 \\
        --test-size 200 --val-size 200                      # smoke test

Outputs in runs/train_selector/<timestamp>/: config.json, TensorBoard events (tags selector/...),
selector.pt (load with ``cgraph_trl.data.selector_data.load_selector``; format in that module), summary.json (also
printed).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time
from pathlib import Path
from typing import Literal

import cgraph_envs
import torch

from cgraph_trl.data.selector_data import collect_labelled_states, save_selector
from cgraph_trl.experiments.config import ConfigError, EnvConfig, run_cli
from cgraph_trl.experiments.run_folder import config_markdown, new_run_dir, repository_runs, save_config, write_summary
from cgraph_trl.experiments.training import load_task, make_env
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger
from cgraph_trl.modules.selector import AttentionSelector
from cgraph_trl.objectives.selector import train_selector
from cgraph_trl.task import UniformExploration, env_sizes

RECIPE = Path(__file__).stem


@dataclasses.dataclass
class Config:
    """Supervised training of a task's attention Selector."""

    task: str = "cart_stem_contact"
    """the task (cgraph_envs.TASKS, or 'package.module:make_task')"""
    seed: int = 0
    """seed of the network initialisation, the env, the exploration policy and the splits"""
    num_states: int = 500_000
    """labelled states to collect over all environments (the authors' code: 500,000 env steps)"""
    num_envs: int = 4096
    """environments simulated together during collection (N)"""
    label: str | None = None
    """training label: one of the task's label entries (cart_stem_contact: config_rule, contact; None: the task's
    selector_label_key)"""
    policy: Literal["task", "uniform"] = "task"
    """exploration policy: the task's (cart_stem_contact: held +-1 then uniform actions), or uniform actions"""
    options: tuple[str, ...] = ()
    """task-specific environment options as key=value (see the task's page in docs/envs/)"""
    test_size: int = 50_000
    """held-out test states (class-balanced; paper: 50,000)"""
    val_size: int = 50_000
    """validation states (class-balanced) that choose the kept weights"""
    batch_size: int = 1024
    """minibatch size (the authors' code: 64; a large batch gives the same accuracy in far fewer optimiser steps on
    CPU)"""
    lr: float = 1e-3
    """Adam learning rate (the authors' code: 1e-4; raised with the batch size)"""
    epochs: int = 40
    """training epochs (the best-validation epoch's weights are kept)"""
    num_cells: int = 256
    """hidden width of the encoder F (paper: 256)"""
    depth: int = 3
    """hidden layers of the encoder F (paper: 3)"""
    identifier_dim: int = 64
    """dimension d of the node identifiers h_i and of F's output (paper: 64)"""
    device: str = "cpu"
    """torch/Warp device of the environments and of the Selector"""
    torch_threads: int = 0
    """torch CPU threads (0: torch's default; 1 avoids thread contention on a small machine shared with other jobs)"""
    root: str | None = None
    """folder that holds runs/<recipe>/<timestamp>/ (None: the repository's runs/)"""
    progress: bool = True
    """show progress bars"""


def first_occurrences(observation: torch.Tensor) -> torch.Tensor:
    """Rows of the first occurrence of each distinct observation row (exact float equality), ascending, int64.

    The dynamics revisit a few states exactly (docs/method.md#selector-training); keeping one copy guarantees that no
    state is in two splits.
    """
    _, inverse = torch.unique(observation, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(observation), dtype=torch.int64)
    first.scatter_reduce_(0, inverse, torch.arange(len(observation)), reduce="amin")
    return first.sort().values


def balanced_rows(labels: torch.Tensor, num_nodes: int, generator: torch.Generator) -> torch.Tensor:
    """Rows of a random class-balanced subset (the smallest class's count of each class), in random order, int64.

    ``train_selector`` cuts its splits from the rows it keeps in the order it first drew them, so with unbalanced
    input the larger classes fill its test split first; balanced input in random order gives every split the same
    class proportions (``train_selector``'s own balancing then keeps every row).
    """
    order = torch.randperm(len(labels), generator=generator)
    smallest = int(torch.bincount(labels, minlength=num_nodes).min())
    if smallest == 0:
        raise ValueError(f"no state of some node was collected (counts {torch.bincount(labels).tolist()}).")
    rows = torch.cat([order[labels[order] == node][:smallest] for node in range(num_nodes)])
    return rows[torch.randperm(len(rows), generator=generator)]


def cross_table(rows: torch.Tensor, columns: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Counts of (row label, column label) pairs, int64 [num_nodes, num_nodes]."""
    table = torch.zeros(num_nodes * num_nodes, dtype=torch.int64)
    table.index_add_(0, (rows * num_nodes + columns).cpu(), torch.ones(len(rows), dtype=torch.int64))
    return table.view(num_nodes, num_nodes)


def duplicate_states(first: torch.Tensor, second: torch.Tensor) -> int:
    """Number of distinct observation rows present in both sets (exact float equality)."""
    first, second = torch.unique(first, dim=0), torch.unique(second, dim=0)
    return len(first) + len(second) - len(torch.unique(torch.cat([first, second]), dim=0))


def machine() -> dict[str, str | int]:
    """Where the figures come from."""
    return {"date": datetime.datetime.now().isoformat(timespec="seconds"), "platform": platform.platform(),
            "cpu_count": os.cpu_count() or 0, "torch_threads": torch.get_num_threads(), "torch": torch.__version__}


def main(config: Config) -> dict:
    if config.test_size < 1 or config.val_size < 1:
        raise ConfigError(f"test_size and val_size must be positive, got {config.test_size} and {config.val_size}")
    if config.torch_threads < 0:
        raise ConfigError(f"torch_threads must be >= 0 (0: torch's default), got {config.torch_threads}")
    for name in ("num_states", "num_envs", "batch_size", "epochs", "num_cells", "depth", "identifier_dim"):
        if getattr(config, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(config, name)}")
    if not config.lr > 0:
        raise ConfigError(f"--lr must be > 0, got {config.lr}")
    if config.test_size + config.val_size >= config.num_states:
        raise ConfigError(f"--num-states {config.num_states} cannot hold test {config.test_size} + validation "
                          f"{config.val_size} + some training states")
    task = load_task(config.task, cgraph_envs.make_task)
    label_keys = list(dict.fromkeys(task.label_keys.values()))
    label_key = config.label or task.selector_label_key
    if label_key not in label_keys:
        raise ConfigError(f"task {task.name!r} has no label entry {label_key!r}; choose from {label_keys}")
    config = dataclasses.replace(config, label=label_key)
    run_dir = new_run_dir(repository_runs(__file__, config.root), RECIPE)
    save_config(run_dir / "config.json", config)
    logger = TrainingLogger(run_dir)
    logger.text("selector/config", config_markdown(dataclasses.asdict(config)))
    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator(device=config.device).manual_seed(config.seed)

    # ---------------------------------------------------------------- labelled states
    start = time.perf_counter()
    env = make_env(task, EnvConfig(device=config.device, options=config.options), config.num_envs, seed=config.seed,
                   features=("reset_nonfinite",))
    exploration = task.exploration if config.policy == "task" else UniformExploration()
    others = [key for key in label_keys if key != label_key]
    data = collect_labelled_states(env, config.num_states, label_key=label_key, exploration=exploration,
                                   record_keys=others, generator=generator, progress=config.progress).cpu()
    data.set(label_key, data["label"])
    collect_seconds = time.perf_counter() - start
    num_collected = len(data)
    data = data[first_occurrences(data["observation"])]
    num_nodes = task.num_nodes
    labels = {key: data[key] for key in label_keys}  # of the distinct states
    first, second = label_key, (others or [label_key])[0]
    label_cross_table = cross_table(labels[first], labels[second], num_nodes)

    # ---------------------------------------------------------------- balanced, disjoint splits; training
    rows = balanced_rows(data["label"], num_nodes, torch.Generator().manual_seed(config.seed))
    if config.test_size + config.val_size >= len(rows):
        raise ConfigError(f"{len(rows)} balanced states cannot hold test {config.test_size} + validation "
                         f"{config.val_size} + some training states; collect more (--num-states).")
    graph = ConfigurationGraph(task.neighbours, identifier_dim=config.identifier_dim, names=task.node_names)
    selector = AttentionSelector(graph, env_sizes(env).obs_dim, num_cells=config.num_cells,
                                 depth=config.depth).to(config.device)
    start = time.perf_counter()
    report = train_selector(selector, data["observation"][rows], data["label"][rows], batch_size=config.batch_size,
                            lr=config.lr, max_epochs=config.epochs, val_fraction=config.val_size / len(rows),
                            test_fraction=config.test_size / len(rows), balance=False, seed=config.seed,
                            progress=config.progress)
    train_seconds = time.perf_counter() - start
    test_rows, train_rows = rows[report.test_index], rows[report.train_index]
    with torch.no_grad():
        predicted = selector.logits(data["observation"][test_rows].to(config.device)).argmax(-1).cpu()
    selector_agreement = {key: float((predicted == data[key][test_rows]).double().mean()) for key in label_keys}

    # ---------------------------------------------------------------- outputs
    per_class = dict(zip(task.node_names, report.per_class_test_accuracy, strict=True))
    summary = {
        "recipe": RECIPE,
        "task": task.name,
        "run_dir": str(run_dir),
        "label": label_key,
        "test_accuracy": report.test_accuracy,
        "val_accuracy": report.val_accuracy,
        "train_accuracy": report.train_accuracy,
        "per_class_test_accuracy": per_class,
        "test_confusion_matrix": report.confusion_matrix,
        "sizes": {"collected": num_collected, "distinct": len(data), **report.sizes},
        "test_class_counts": torch.bincount(data["label"][test_rows], minlength=num_nodes),
        "distinct_class_counts": {key: torch.bincount(value, minlength=num_nodes) for key, value in labels.items()},
        "exact_duplicate_states_train_test": duplicate_states(data["observation"][train_rows],
                                                              data["observation"][test_rows]),
        "label_agreement": {f"{first}_vs_{second}": float((labels[first] == labels[second]).double().mean())},
        "label_cross_counts": {f"{first}_vs_{second}": label_cross_table},
        "selector_label_agreement_on_test": selector_agreement,
        "epochs": report.epochs,
        "best_epoch": report.best_epoch,
        "collect_seconds": collect_seconds,
        "train_seconds": train_seconds,
        "checkpoint": str(run_dir / "selector.pt"),
        "machine": machine(),
    }
    save_selector(run_dir / "selector.pt", selector, metadata={
        "label_key": label_key, "test_accuracy": report.test_accuracy,
        "per_class_test_accuracy": report.per_class_test_accuracy, "config": dataclasses.asdict(config),
    })
    step = report.epochs
    logger.scalars({
        "selector/accuracy/train": report.train_accuracy,
        "selector/accuracy/val": report.val_accuracy,
        "selector/accuracy/test": report.test_accuracy,
        **{f"selector/accuracy/test_{name}": value for name, value in per_class.items()},
        **{f"selector/label_agreement/{name}": value for name, value in summary["label_agreement"].items()},
        **{f"selector/test_agreement_with_{name}": value for name, value in selector_agreement.items()},
        "selector/best_epoch": report.best_epoch,
        "selector/time/collect_s": collect_seconds,
        "selector/time/train_s": train_seconds,
    }, step)
    logger.text("selector/test_confusion_matrix", "rows: true node, columns: predicted node\n\n"
                + "\n".join(f"    {row}" for row in report.confusion_matrix.tolist()), step)
    logger.close()
    write_summary(run_dir / "summary.json", summary)
    print(json.dumps(json.loads((run_dir / "summary.json").read_text()), indent=2))
    return summary


if __name__ == "__main__":
    run_cli(main, Config)
