"""ConfigurationGraph: slot order, padded neighbourhood tensors, validation and goal codes."""

from __future__ import annotations

import pytest
import torch

from cgraph_trl.graph import ConfigurationGraph

CART_STEM = [[0, 1], [0, 1, 2], [1, 2]]
ROD = [[0, 4], [1, 4], [2], [3, 2], [4]]


def test_cart_stem_contact_slots_match_reference():
    """Node 1 of [[0,1],[0,1,2],[1,2]] orders its slots [1, 0, 2]; padding repeats slot 0."""
    graph = ConfigurationGraph(CART_STEM, identifier_dim=4)
    assert graph.num_nodes == 3 and graph.max_degree == 3
    assert graph.neighbour_index.tolist() == [[0, 1, 0], [1, 0, 2], [2, 1, 2]]
    assert graph.neighbour_mask.tolist() == [[True, True, False], [True, True, True], [True, True, False]]
    assert graph.degree.tolist() == [2, 3, 2]
    assert graph.slot_of.tolist() == [[0, 1, -1], [1, 0, 2], [-1, 1, 0]]
    assert graph.edges.tolist() == [[0, 1], [1, 0], [1, 2], [2, 1]]
    assert graph.neighbours_of(1) == [1, 0, 2]


def test_rod_graph_degree_one_nodes_and_self_added():
    """Directed Rod graph: nodes 2 and 4 have degree 1; a list that omits the node gets it in slot 0."""
    graph = ConfigurationGraph(ROD, identifier_dim=10)
    assert graph.degree.tolist() == [2, 2, 1, 2, 1]
    assert graph.neighbour_index[2].tolist() == [2, 2]
    assert graph.edges.tolist() == [[0, 4], [1, 4], [3, 2]]
    assert ConfigurationGraph([[1], [0]]).neighbour_index.tolist() == [[0, 1], [1, 0]]


def test_identifiers_are_standard_normal_parameters():
    """Identifiers are a learnable [num_nodes, d] parameter drawn from N(0, I) (seeded: the 0.02 bound on the mean of
    12,800 draws is 2.3 standard errors: an unseeded draw misses it 2 % of the time, and did after other tests)."""
    torch.manual_seed(0)
    graph = ConfigurationGraph([[0]] * 200, identifier_dim=64)
    assert isinstance(graph.identifiers, torch.nn.Parameter) and graph.identifiers.shape == (200, 64)
    assert abs(graph.identifiers.mean().item()) < 0.02
    assert abs(graph.identifiers.std().item() - 1.0) < 0.02


@pytest.mark.parametrize(
    ("neighbours", "message"),
    [
        ([], "non-empty"),
        ("01", "non-empty"),
        ([[0], [5]], "node 1: neighbour 5 is not a node"),
        ([[0], [-1]], "node 1: neighbour -1"),
        ([[0, 1, 1], [1]], "node 0: duplicate"),
        ([[0], []], "node 1: empty"),
        ([[0], [0.5]], "node 1: neighbour 0.5 is not an integer"),
        ([[True], [1]], "node 0: neighbour True"),
        ([[0], 1], "node 1: neighbours must be a sequence"),
    ],
)
def test_invalid_neighbours_raise_naming_the_node(neighbours, message):
    """Bad neighbour lists raise ValueError with the offending node in the message."""
    with pytest.raises(ValueError, match=message):
        ConfigurationGraph(neighbours)


def test_bad_options_raise():
    """Wrong names count, identifier_dim or goal-code mode raise ValueError."""
    with pytest.raises(ValueError, match="names"):
        ConfigurationGraph(CART_STEM, names=["a", "b"])
    with pytest.raises(ValueError, match="identifier_dim"):
        ConfigurationGraph(CART_STEM, identifier_dim=0)
    with pytest.raises(ValueError, match="goal_code_mode"):
        ConfigurationGraph(CART_STEM, goal_code_mode="onehot")


def test_goal_code_paper_mode_is_detached_identifier():
    """Paper mode: goal_code(g) = h_g, without gradient to the identifiers."""
    graph = ConfigurationGraph(CART_STEM, identifier_dim=5)
    goal = torch.tensor([[2, 0], [1, 1]])
    code = graph.goal_code(goal)
    assert graph.goal_code_dim == 5 and code.shape == (2, 2, 5)
    assert torch.equal(code, graph.identifiers[goal]) and not code.requires_grad


def test_goal_code_one_hot_mode_uses_local_slot():
    """One-hot mode: code = one-hot of the goal's slot in the start node's order, padded to max_degree."""
    graph = ConfigurationGraph(CART_STEM, goal_code_mode="one_hot")
    code = graph.goal_code(torch.tensor([0, 2, 1, 1]), torch.tensor([1, 1, 0, 2]))
    assert graph.goal_code_dim == 3
    assert code.tolist() == [[0, 1, 0], [0, 0, 1], [0, 1, 0], [0, 1, 0]]
    with pytest.raises(ValueError, match="not neighbours"):
        graph.goal_code(torch.tensor([2]), torch.tensor([0]))
    with pytest.raises(ValueError, match="start node"):
        graph.goal_code(torch.tensor([1]))


@pytest.mark.parametrize("mode", ["paper", "one_hot"])
def test_repeated_graph_is_a_disjoint_union_with_the_same_codes(mode):
    """Stacked runs: run c of a stack of the Rod graph holds nodes [5c, 5c + 5) with the same neighbourhoods shifted,
    names prefixed by the run, no edge between runs, and every run's goal codes equal to the original's."""
    graph = ConfigurationGraph(ROD, identifier_dim=3, names=list("abcde"), goal_code_mode=mode)
    union = graph.repeated(3)
    assert union.num_nodes == 15 and union.max_degree == graph.max_degree and union.goal_code_mode == mode
    for copy in range(3):
        block = slice(5 * copy, 5 * copy + 5)
        assert torch.equal(union.neighbour_index[block], graph.neighbour_index + 5 * copy)
        assert torch.equal(union.neighbour_mask[block], graph.neighbour_mask)
        assert union.names[block] == tuple(f"run_{copy}/{name}" for name in "abcde")
        start, goal = graph.edges.T
        assert torch.equal(union.goal_code(goal + 5 * copy, start + 5 * copy), graph.goal_code(goal, start))
    assert bool(((union.edges // 5)[:, 0] == (union.edges // 5)[:, 1]).all())  # no edge leaves its copy
    assert union.edges.shape[0] == 3 * graph.edges.shape[0]
    assert graph.repeated(1) is graph
    with pytest.raises(ValueError, match="stack"):
        graph.repeated(0)
