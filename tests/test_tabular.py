"""Tabular PERM-QN: the update rule, the recall wiring, checkpoints and resume."""

import torch
import pytest

from permqn.learners.tabular import Recaller, TabularTrainer, q_update, frontier_direction
from permqn.common.config import load_config
from permqn.envs.coverage import OBSTACLE, VISITED, UNKNOWN
from permqn.paper.memory import TrajectoryMemory


@pytest.mark.parametrize("weight,expected", [(1.0, 0.55), (0.5, 0.275)])
def test_q_update_eq1_eq14(weight, expected):
    q = torch.zeros(3, 4)
    q[1] = torch.tensor([0.0, 1.0, 0.5, 0.0])
    # td = r + gamma * max Q(s') - Q(s, a) = 1 + 0.1 * 1.0 - 0 = 1.1; alpha = 0.5 -> 0.55 * weight
    q_update(q, torch.tensor([0]), torch.tensor([2]), torch.tensor([1.0]), torch.tensor([1]),
             torch.tensor([False]), alpha=0.5, gamma=0.1, weight=weight)
    assert q[0, 2].item() == pytest.approx(expected)


def test_q_update_terminal_has_no_successor_value():
    q = torch.zeros(2, 4)
    q[1] = 10.0
    q_update(q, torch.tensor([0]), torch.tensor([0]), torch.tensor([1.0]), torch.tensor([1]),
             torch.tensor([True]), alpha=1.0, gamma=0.9)
    assert q[0, 0].item() == pytest.approx(1.0)  # 0 + 1 * (1 + 0 - 0)


def test_frontier_direction_picks_shortest_first_move():
    k = torch.full((1, 3, 3), VISITED, dtype=torch.int8)
    k[0, 2, 2] = UNKNOWN
    k[0, 1, 2] = OBSTACLE
    # from (0, 2): down is blocked; the path left-down-down-right has length 4 via (0,1)
    d, length, blocked, targets = frontier_direction(k, torch.tensor([[0, 2]]))
    assert (d.item(), length.item()) == (2, 4)
    assert blocked.item() == 1 + 2 + 8  # up (off map), down (obstacle), right (off map)
    assert targets.item() == 0  # the only open neighbour (left) is visited
    # from (2, 1) the unknown cell (2, 2) is the right neighbour: a target at distance 1
    d, length, blocked, targets = frontier_direction(k, torch.tensor([[2, 1]]))
    assert (d.item(), length.item(), targets.item()) == (3, 1, 8)
    assert blocked.item() == 2  # down is off the map


def _memory_with_path():
    mem = TrajectoryMemory(capacity=2, mu=(0.5, 0.3, 0.2), retrieve_k=1)
    # states 5 -> 6 with action 3 (right), then the final state
    mem.add(torch.tensor([5, 6]), torch.tensor([[1, 1], [1, 2]]), torch.tensor([3, -1]), 1.0, 1.0, 1.0,
            torch.zeros(64))
    return mem


@pytest.mark.parametrize("stagnate,free,fires", [(True, True, True), (False, True, False), (True, False, False)])
def test_recall_fires_exactly_when_conditions_hold(stagnate, free, fires):
    mem = _memory_with_path()
    rec = Recaller(mem, batch=1, window=3, repeat_limit=10)
    visited = torch.zeros(1, 4, 4, dtype=torch.bool)
    fu = torch.tensor([[False, False, False, free]])
    state = torch.tensor([5])
    # window = 3: stagnation on the 3rd step in a row without a new cell
    steps = 3 if stagnate else 2
    for i in range(steps):
        a, fired = rec(state, torch.tensor([0]), torch.tensor([i == 0 and False]), fu, visited)
    assert bool(fired.item()) == fires
    assert a.item() == (3 if fires else 0)
    assert mem.recalls == int(fires)


def _cfg(**over):
    items = ["env.random_height=8", "env.random_width=8", "env.budget_factor=1.0", "tabular.robots=2",
             "train.episodes=4", "replay.capacity=64", "replay.batch_size=4", "train.eval_every=2"]
    items += [f"{k}={v}" for k, v in over.items()]
    return load_config(None, items)


def test_checkpoint_round_trip(tmp_path):
    torch.set_num_threads(1)
    tr = TabularTrainer(_cfg())
    tr.run_round()
    path = tmp_path / "c.pt"
    torch.save(tr.state_dict(), path)
    ck = torch.load(path, weights_only=True)
    tr2 = TabularTrainer(_cfg())
    tr2.load_state_dict(ck, path)
    assert torch.equal(tr2.q, tr.q) and tr2.round == tr.round == 1
    assert len(tr2.buffer) == len(tr.buffer) and len(tr2.memory) == len(tr.memory)
    # both continue identically
    tr.run_round()
    tr2.run_round()
    assert torch.equal(tr2.q, tr.q)


@pytest.mark.parametrize("margin,taken,expected", [
    # values [1.0, 0.98, 0.5, -1e9 (masked)]
    (-0.0, [5, 0, 0, 0], 0),   # margin 0: only action 0 is a candidate, taken or not
    (0.05, [0, 0, 0, 0], 0),   # candidates {0, 1}, none taken: the higher value
    (0.05, [2, 1, 0, 0], 1),   # candidates {0, 1}: 1 taken fewer times (1 < 2)
    (1.0, [2, 1, 0, 0], 2),    # candidates {0, 1, 2} (0.5 >= 1.0 - 1.0): 2 never taken; 3 stays masked
])
def test_guarded_greedy(margin, taken, expected):
    from permqn.learners.tabular import guarded_greedy

    values = torch.tensor([[1.0, 0.98, 0.5, -1e9]])
    assert guarded_greedy(values, torch.tensor([taken]), margin).item() == expected


@pytest.mark.parametrize("fd,n", [(4, 256 + 16 * 4 * 16), (40, 256 + 16 * 40 * 16)])
def test_frontier_dist_sets_table_size(fd, n):
    from permqn.learners.tabular import StateEncoder

    # 256 near states + 16 first-move patterns x fd distances x 16 blocked patterns
    assert StateEncoder("frontier_neighbours", 8, 8, 10, frontier_dist=fd).n_states == n


@pytest.mark.parametrize("robots", [2, 4])
def test_finished_robots_stop_marking_visited(robots):
    """A robot that ended its episode keeps stepping with the batch; its later cells must not enter
    ``visited`` (the Eq 15 signature stored in memory and the logged image)."""
    from permqn.learners.tabular import TabularTrainer
    from permqn.common.config import load_config

    # random moves with high-cost terrain: batteries run empty after different numbers of steps,
    # with cells left to cover
    cfg = load_config(None, ["env.random_height=8", "env.random_width=8", "env.obstacle_density=0.0",
                             "env.budget_factor=1.0", "env.high_cost_density=0.4", "env.high_cost=4.0",
                             f"tabular.robots={robots}", "tabular.epsilon_start=1.0", "replay.enabled=false",
                             "tabular.state=position", "seed=3"])
    trainer = TabularTrainer(cfg)
    stats = trainer.run_round()
    lengths = [m["steps"] for m in stats]
    assert len(set(lengths)) > 1  # some robots finished while others still ran
    assert min(m["coverage"] for m in stats) < 1.0
    for m in stats:
        # every visited cell is one the episode's robot stood on: exactly n_visited of them
        assert int(m["visited"].sum()) == round(m["coverage"] * m["n_free"])
    sig = trainer.memory.signatures
    assert sig.shape[0] == robots
