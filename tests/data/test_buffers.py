"""NodeReplayBuffers: routing by owner node, stacked [num_nodes, batch] samples, ready mask, exact checkpoint resume."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from cgraph_trl.data import NodeReplayBuffers


def transitions(values, nodes) -> TensorDict:
    """Flat transitions whose observation (2 entries) and reward hold a recognisable value per transition."""
    v = torch.tensor(values, dtype=torch.float32)
    return TensorDict({
        "observation": torch.stack([v, -v], dim=-1),
        "action": v[:, None] / 100,
        "reward": v[:, None],
        "node": torch.tensor(nodes),
        "next": {"observation": torch.stack([v + 1, -v - 1], dim=-1), "done": torch.zeros(len(values), 1, dtype=bool),
                 "node": torch.tensor(nodes)},
    }, batch_size=[len(values)])


def test_extend_routes_by_node_and_sample_shapes():
    """Transitions land in their owner's buffer; samples are [num_nodes, batch] and come from that node only."""
    buffers = NodeReplayBuffers(3, capacity=100, batch_size=4, seed=0)
    buffers.extend(transitions([1, 2, 3, 10, 11, 4, 5, 6], [0, 0, 0, 1, 1, 0, 0, 0]))
    buffers.extend(transitions([], []))  # an empty call is a no-op
    assert buffers.lengths().tolist() == [6, 2, 0] and len(buffers) == 8
    batch, ready = buffers.sample()
    assert batch.batch_size == torch.Size([3, 4])
    assert batch["observation"].shape == (3, 4, 2) and batch["next", "done"].shape == (3, 4, 1)
    assert ready.tolist() == [True, False, False]  # ready = more than batch_size stored
    assert set(batch["reward"][0].flatten().tolist()) <= {1.0, 2.0, 3.0, 4.0, 5.0, 6.0}
    assert set(batch["reward"][1].flatten().tolist()) <= {10.0, 11.0}  # not ready: repeats what it holds
    assert (batch["node"][0] == 0).all() and (batch["node"][1] == 1).all()
    assert (batch["reward"][2] == 0).all() and (batch["observation"][2] == 0).all()  # empty: zeros
    torch.testing.assert_close(batch["next", "observation"][..., 0], batch["observation"][..., 0] + torch.tensor(
        [[1.0] * 4, [1.0] * 4, [0.0] * 4]))


def test_ready_threshold_and_fifo_capacity():
    """A node is ready only above batch_size; past capacity the oldest transitions are overwritten."""
    buffers = NodeReplayBuffers(2, capacity=5, batch_size=4, seed=1)
    buffers.extend(transitions([1, 2, 3, 4], [1, 1, 1, 1]))
    assert buffers.ready().tolist() == [False, False]
    buffers.extend(transitions([5, 6, 7], [1, 1, 1]))
    assert buffers.ready().tolist() == [False, True] and buffers.lengths().tolist() == [0, 5]
    stored = sorted(buffers.buffers[1].storage.get(torch.arange(5))["reward"].flatten().tolist())
    assert stored == [3.0, 4.0, 5.0, 6.0, 7.0]


def test_sampling_is_uniform_over_a_node():
    """Every stored transition of a node is drawn with about the same frequency."""
    buffers = NodeReplayBuffers(1, capacity=10, batch_size=2000, seed=2)
    buffers.extend(transitions([0, 1, 2, 3], [0, 0, 0, 0]))
    counts = torch.bincount(buffers.sample()[0]["reward"].flatten().long(), minlength=4).float()
    assert (counts / 2000 - 0.25).abs().max() < 0.04  # 5 sigma of a binomial(2000, 0.25) share is 0.048


def test_state_dict_round_trip_reproduces_next_sample():
    """Loading a state_dict into fresh buffers gives the same next samples and keeps the FIFO cursor."""
    buffers = NodeReplayBuffers(3, capacity=6, batch_size=4, seed=3)
    buffers.extend(transitions(list(range(10)), [0, 1] * 5))
    buffers.sample()
    restored = NodeReplayBuffers(3, capacity=6, batch_size=4, seed=99)
    restored.load_state_dict(buffers.state_dict())
    for _ in range(2):
        (a, ready_a), (b, ready_b) = buffers.sample(), restored.sample()
        assert (a == b).all() and (ready_a == ready_b).all()
    more = transitions([20, 21, 22, 23], [0, 0, 0, 0])
    buffers.extend(more)
    restored.extend(more)
    assert (buffers.sample()[0] == restored.sample()[0]).all()
    stored = buffers.buffers[0].storage.get(torch.arange(6))["reward"].flatten().tolist()
    assert stored == restored.buffers[0].storage.get(torch.arange(6))["reward"].flatten().tolist()
    with pytest.raises(ValueError, match="capacity"):
        NodeReplayBuffers(3, capacity=7, batch_size=4).load_state_dict(buffers.state_dict())


def test_bad_input_is_rejected():
    """Out-of-range owners, non-flat batches and sampling empty buffers raise ValueError."""
    buffers = NodeReplayBuffers(2, capacity=10, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="every buffer is empty"):
        buffers.sample()
    with pytest.raises(ValueError, match="node"):
        buffers.extend(transitions([1], [2]))
    with pytest.raises(ValueError, match="flat"):
        buffers.extend(transitions([1, 2], [0, 0]).reshape(1, 2))


def test_sample_rounds_draws_every_rounds_batch_from_each_nodes_own_data():
    """sample_rounds(R): [R, K, B] with row k only from node k's transitions, independent rounds, the ready mask of
    sample(), and a clear error for R = 0."""
    buffers = NodeReplayBuffers(2, capacity=100, batch_size=4, seed=0)
    node = torch.tensor([0] * 10 + [1] * 3)
    buffers.extend(TensorDict({"node": node, "value": torch.arange(13.0)}, [13]))
    batches, ready = buffers.sample_rounds(50)
    assert batches.batch_size == torch.Size([50, 2, 4]) and ready.tolist() == [True, False]
    assert bool((batches["node"][:, 0] == 0).all()) and bool((batches["node"][:, 1] == 1).all())
    assert set(batches["value"][:, 0].flatten().tolist()) == set(range(10))  # 200 draws cover node 0's 10 values
    assert not torch.equal(batches["value"][0], batches["value"][1])
    with pytest.raises(ValueError, match="rounds must be a positive integer"):
        buffers.sample_rounds(0)


def test_a_generator_state_of_another_device_type_seeds_the_generator_instead():
    """A saved state that a CPU generator cannot take (here a Philox-sized state, as CUDA saves) still loads: the
    generator is seeded from it, deterministically."""
    buffers = NodeReplayBuffers(1, capacity=10, batch_size=2, seed=0)
    buffers.extend(TensorDict({"node": torch.zeros(5, dtype=torch.long), "value": torch.arange(5.0)}, [5]))
    state = buffers.state_dict()
    state["nodes"][0]["generator"] = torch.arange(16, dtype=torch.uint8)
    draws = []
    for _ in range(2):
        restored = NodeReplayBuffers(1, capacity=10, batch_size=2, seed=1)
        restored.load_state_dict(state)
        draws.append(restored.sample()[0]["value"])
    assert torch.equal(draws[0], draws[1])
