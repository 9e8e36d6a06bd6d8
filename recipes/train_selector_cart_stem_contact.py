"""Train the attention Selector of CartStemContact on labelled states (algorithm.md 6, project decisions 1-2).

States come from the reference exploration policy (per 30-step episode: a random +-1 action held for 9 actions,
then uniform actions), run on many environments at once; each pre-action state is labelled with the paper's
geometric rule (default) or the simulated contact label. Exact duplicate states are dropped (so no state is in two
splits), the classes are balanced and cut into disjoint train / validation / test splits (test: 50,000 states), and
the Selector (F = MLP 8 -> 256^3 -> 64, identifiers of dimension 64) is trained by cross-entropy on its attention
logits. The run also reports how often the rule label agrees with the simulated contact label (the rule ignores the
0.3 cm band where the stem touches before the cart passes the margin).

Run:
    python recipes/train_selector_cart_stem_contact.py                      # 500k states, rule labels
    python recipes/train_selector_cart_stem_contact.py --torch-threads 1    # the same on a small shared CPU
    python recipes/train_selector_cart_stem_contact.py --label contact      # simulated contact labels
    python recipes/train_selector_cart_stem_contact.py --num-states 2000 --num-envs 64 --epochs 2 \\
        --test-size 200 --val-size 200                                       # smoke test

Outputs in runs/train_selector_cart_stem_contact/<timestamp>/: config.json, TensorBoard events (tags selector/...),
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

import torch
import tyro
from cgraph_envs import CartStemContactEnv

from cgraph_trl.data.selector_data import collect_labelled_states, save_selector
from cgraph_trl.graph import ConfigurationGraph
from cgraph_trl.logging import TrainingLogger, config_markdown, new_run_dir, save_config, write_summary
from cgraph_trl.modules.selector import AttentionSelector
from cgraph_trl.objectives.selector import train_selector

RECIPE = Path(__file__).stem
NEIGHBOURS = [[0, 1], [0, 1, 2], [1, 2]]
NODE_NAMES = ("left", "none", "right")
LABEL_KEYS = {"rule": "config_rule", "contact": "contact"}


@dataclasses.dataclass
class Config:
    """Supervised training of the CartStemContact attention Selector."""

    seed: int = 0
    """seed of the network initialisation, the env, the exploration policy and the splits"""
    num_states: int = 500_000
    """labelled states to collect over all environments (reference: 500,000 env steps)"""
    num_envs: int = 4096
    """environments simulated together during collection (N)"""
    label: Literal["rule", "contact"] = "rule"
    """training label: the paper's geometric rule, or the simulated contact label"""
    policy: Literal["reference", "uniform"] = "reference"
    """exploration policy: the reference's held +-1 then uniform actions, or uniform actions throughout"""
    reset_mode: Literal["fixed", "sofagym2022"] = "fixed"
    """reset distribution (envs.md 1.8): the fixed clamp, or the reference's sign-flip clamp with goal lag"""
    test_size: int = 50_000
    """held-out test states (class-balanced; paper: 50,000)"""
    val_size: int = 50_000
    """validation states (class-balanced) that choose the kept weights"""
    batch_size: int = 1024
    """minibatch size (reference: 64; a large batch gives the same accuracy in far fewer optimiser steps on CPU)"""
    lr: float = 1e-3
    """Adam learning rate (reference: 1e-4; raised with the batch size)"""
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

    The dynamics revisit a few states exactly (a cart back at the same clamped position with the beam settled the
    same way, ~0.07 % of the rows of a 500k run); keeping one copy guarantees that no state is in two splits.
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
        raise ValueError(f"test_size and val_size must be positive, got {config.test_size} and {config.val_size}")
    if config.torch_threads < 0:
        raise ValueError(f"torch_threads must be >= 0 (0: torch's default), got {config.torch_threads}")
    root = Path(config.root) if config.root else Path(__file__).resolve().parents[1] / "runs"
    run_dir = new_run_dir(root, RECIPE)
    save_config(run_dir / "config.json", config)
    logger = TrainingLogger(run_dir)
    logger.text("selector/config", config_markdown(dataclasses.asdict(config)))
    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator(device=config.device).manual_seed(config.seed)

    # ---------------------------------------------------------------- labelled states
    start = time.perf_counter()
    env = CartStemContactEnv(config.num_envs, device=config.device, reset_mode=config.reset_mode, seed=config.seed,
                             on_nonfinite="reset")
    data = collect_labelled_states(env, config.num_states, label_key=LABEL_KEYS[config.label], policy=config.policy,
                                   record_keys=("config_rule", "contact"), generator=generator,
                                   progress=config.progress).cpu()
    collect_seconds = time.perf_counter() - start
    num_collected = len(data)
    data = data[first_occurrences(data["observation"])]
    num_nodes = len(NEIGHBOURS)
    rule, contact = data["config_rule"], data["contact"]  # of the distinct states
    rule_vs_contact = cross_table(rule, contact, num_nodes)

    # ---------------------------------------------------------------- balanced, disjoint splits; training
    rows = balanced_rows(data["label"], num_nodes, torch.Generator().manual_seed(config.seed))
    if config.test_size + config.val_size >= len(rows):
        raise ValueError(f"{len(rows)} balanced states cannot hold test {config.test_size} + validation "
                         f"{config.val_size} + some training states; collect more (--num-states).")
    graph = ConfigurationGraph(NEIGHBOURS, identifier_dim=config.identifier_dim, names=NODE_NAMES)
    selector = AttentionSelector(graph, data["observation"].shape[-1], num_cells=config.num_cells,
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
    selector_agreement = {name: float((predicted == data[key][test_rows]).double().mean())
                          for name, key in LABEL_KEYS.items()}

    # ---------------------------------------------------------------- outputs
    per_class = dict(zip(NODE_NAMES, report.per_class_test_accuracy, strict=True))
    summary = {
        "recipe": RECIPE,
        "run_dir": str(run_dir),
        "label": config.label,
        "test_accuracy": report.test_accuracy,
        "val_accuracy": report.val_accuracy,
        "train_accuracy": report.train_accuracy,
        "per_class_test_accuracy": per_class,
        "test_confusion_matrix": report.confusion_matrix,
        "sizes": {"collected": num_collected, "distinct": len(data), **report.sizes},
        "test_class_counts": torch.bincount(data["label"][test_rows], minlength=num_nodes),
        "distinct_class_counts": {
            "rule": torch.bincount(rule, minlength=num_nodes), "contact": torch.bincount(contact, minlength=num_nodes)
        },
        "exact_duplicate_states_train_test": duplicate_states(data["observation"][train_rows],
                                                              data["observation"][test_rows]),
        "rule_contact_agreement": float((rule == contact).double().mean()),
        "rule_vs_contact_counts": rule_vs_contact,
        "selector_label_agreement_on_test": selector_agreement,
        "epochs": report.epochs,
        "best_epoch": report.best_epoch,
        "collect_seconds": collect_seconds,
        "train_seconds": train_seconds,
        "checkpoint": str(run_dir / "selector.pt"),
        "machine": machine(),
    }
    save_selector(run_dir / "selector.pt", selector, metadata={
        "label_key": LABEL_KEYS[config.label], "test_accuracy": report.test_accuracy,
        "per_class_test_accuracy": report.per_class_test_accuracy, "config": dataclasses.asdict(config),
    })
    step = report.epochs
    logger.scalars({
        "selector/accuracy/train": report.train_accuracy,
        "selector/accuracy/val": report.val_accuracy,
        "selector/accuracy/test": report.test_accuracy,
        **{f"selector/accuracy/test_{name}": value for name, value in per_class.items()},
        "selector/rule_contact_agreement": summary["rule_contact_agreement"],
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
    main(tyro.cli(Config))
