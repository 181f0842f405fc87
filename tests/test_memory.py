"""Tests for permqn.paper.memory: Eqs 15-16, trajectory memory, stagnation and recall (Algorithm 3)."""

from __future__ import annotations

import io
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from permqn.paper.memory import (
    MemoryRecallModule,
    StagnationDetector,
    TrajectoryMemory,
    euclidean_distance,
    occupancy_signature,
    path_weight,
    recall_actions,
)

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def roundtrip(obj):
    """torch.save + torch.load(weights_only=True) of a state dict."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def line_traj(states, actions, cols=None):
    """A trajectory moving along row 0; ``cols`` gives each step's column (default 0, 1, 2, ...)."""
    t = len(states)
    cols = list(range(t)) if cols is None else cols
    positions = torch.tensor([[0, c] for c in cols])
    return torch.tensor(states), positions, torch.tensor(actions)


def recall1(mem, state, free=(True, True, True, True), sig=(0.0, 0.0), stagnating=True, **kw):
    """recall_actions for one environment; returns (action, fired) as Python values."""
    act, fired = recall_actions(
        mem,
        torch.tensor([state]),
        torch.tensor([stagnating]),
        torch.tensor([list(free)]),
        torch.tensor([list(sig)]),
        **kw,
    )
    return act.item(), fired.item()


def add(mem, states, actions, success=1.0, sig=(0.0, 0.0), cols=None, eff=0.0, length=1.0):
    s, p, a = line_traj(states, actions, cols)
    return mem.add(s, p, a, success, eff, length, torch.tensor(sig))


# ----------------------------------------------------------------------------------------------
# Eq 16
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, expected",
    [
        # 0.5*1 + 0.3*0.5 + 0.2/10 = 0.5 + 0.15 + 0.02
        ((1.0, 0.5, 10.0, 0.5, 0.3, 0.2), 0.67),
        # 0.2*0 + 0.3*0.8 + 0.5/4 = 0.24 + 0.125
        ((0.0, 0.8, 4.0, 0.2, 0.3, 0.5), 0.365),
        # path length 0 is treated as 1: 0.5*1 + 0.3*0 + 0.2/1
        ((1.0, 0.0, 0.0, 0.5, 0.3, 0.2), 0.7),
        # only compactness: 1.0/2
        ((1.0, 1.0, 2.0, 0.0, 0.0, 1.0), 0.5),
    ],
)
def test_path_weight_hand_values(args, expected):
    out = path_weight(*args)
    assert isinstance(out, float)
    assert out == pytest.approx(expected, abs=1e-12)


def test_path_weight_tensor_broadcast():
    success = torch.tensor([1.0, 0.0])
    length = torch.tensor([2.0, 0.0])
    out = path_weight(success, 0.5, length, 0.5, 0.3, 0.2)
    # [0.5 + 0.15 + 0.2/2, 0 + 0.15 + 0.2/1] = [0.75, 0.35]
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, torch.tensor([0.75, 0.35]))


@pytest.mark.parametrize("mu", [(0.5, 0.3, 0.3), (0.3, 0.3, 0.3), (1.0, 0.0, 1e-5)])
def test_path_weight_mu_sum_error(mu):
    with pytest.raises(ValueError, match=r"path_weight: mu1 \+ mu2 \+ mu3 must sum to 1, got"):
        path_weight(1.0, 1.0, 1.0, *mu)


def test_path_weight_mu_sum_tolerance():
    # off by 5e-7 < 1e-6: accepted; 0.5 + 0.3 + (0.2 + 5e-7)/1
    assert path_weight(1.0, 1.0, 1.0, 0.5, 0.3, 0.2 + 5e-7) == pytest.approx(1.0 + 5e-7)


# ----------------------------------------------------------------------------------------------
# Eq 15 and the signature
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "a, b, expected",
    [
        ([0.0, 0.0], [3.0, 4.0], 5.0),  # sqrt(9 + 16)
        ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], 0.0),
        ([1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0], 2.0),  # sqrt(4)
        (2.0, -1.0, 3.0),  # one dimension: |2 - (-1)|
    ],
)
def test_euclidean_hand_values(a, b, expected):
    out = euclidean_distance(a, b)
    assert isinstance(out, float)
    assert out == pytest.approx(expected)
    out_t = euclidean_distance(torch.tensor(a), torch.tensor(b))
    assert isinstance(out_t, torch.Tensor)
    assert float(out_t) == pytest.approx(expected)


def test_euclidean_broadcast_matrix():
    q = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    m = torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]])
    d = euclidean_distance(q[:, None, :], m[None, :, :])
    # row 0: 0, 5, 1; row 1: sqrt(2), sqrt(4 + 9) = sqrt(13), 1
    expected = torch.tensor([[0.0, 5.0, 1.0], [math.sqrt(2), math.sqrt(13), 1.0]])
    torch.testing.assert_close(d, expected)


def test_occupancy_signature():
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[:2, :2] = True  # the whole top-left block
    mask[0, 3] = True  # one of four cells of the top-right block
    sig = occupancy_signature(mask, grid=2)
    # blocks (row-major): TL 4/4, TR 1/4, BL 0, BR 0
    torch.testing.assert_close(sig, torch.tensor([1.0, 0.25, 0.0, 0.0]))
    batched = occupancy_signature(torch.stack([mask, ~mask]), grid=2)
    torch.testing.assert_close(batched[1], torch.tensor([0.0, 0.75, 1.0, 1.0]))


# ----------------------------------------------------------------------------------------------
# Memory: capacity, replacement, retrieval
# ----------------------------------------------------------------------------------------------


def test_memory_rejects_bad_mu_and_shapes():
    with pytest.raises(ValueError, match="must sum to 1"):
        TrajectoryMemory(4, mu=(0.5, 0.5, 0.5))
    mem = TrajectoryMemory(4)
    s, p, a = line_traj([1, 2], [RIGHT, -1])
    with pytest.raises(ValueError, match="positions"):
        mem.add(s, p[:1], a, 1.0, 0.0, 1.0, torch.zeros(2))
    with pytest.raises(ValueError, match="actions"):
        mem.add(s, p, a[:1], 1.0, 0.0, 1.0, torch.zeros(2))
    mem.add(s, p, a, 1.0, 0.0, 1.0, torch.zeros(2))
    with pytest.raises(ValueError, match="signature"):
        mem.add(s, p, a, 1.0, 0.0, 1.0, torch.zeros(3))


def test_memory_full_replaces_lowest_by_default():
    # docs/spec.md#memory: when full, the lowest-weight trajectory is replaced (even by a lighter one)
    mem = TrajectoryMemory(capacity=2, mu=(0.5, 0.3, 0.2))
    assert mem.replace == "lowest"
    assert add(mem, [1], [-1], success=0.4, sig=(1.0, 0.0))  # 0.4
    assert add(mem, [2], [-1], success=0.8, sig=(2.0, 0.0))  # 0.6
    assert add(mem, [3], [-1], success=0.2, sig=(3.0, 0.0))  # 0.3 replaces the 0.4 in slot 0
    torch.testing.assert_close(mem.weights, torch.tensor([0.3, 0.6], dtype=torch.float64))
    torch.testing.assert_close(mem.signatures[:, 0], torch.tensor([3.0, 2.0]))
    assert add(mem, [4], [-1], success=0.0, sig=(4.0, 0.0))  # 0.2 replaces the 0.3
    torch.testing.assert_close(mem.weights, torch.tensor([0.2, 0.6], dtype=torch.float64))
    with pytest.raises(ValueError, match="replace"):
        TrajectoryMemory(2, replace="heaviest")


def test_memory_capacity_and_replacement_by_weight():
    # mu = (0.5, 0.3, 0.2), efficiency 0, path length 1: weight = 0.5*success + 0.2
    mem = TrajectoryMemory(capacity=2, mu=(0.5, 0.3, 0.2), replace="lighter")
    assert add(mem, [1], [-1], success=0.4, sig=(1.0, 0.0))  # 0.4
    assert add(mem, [2], [-1], success=0.8, sig=(2.0, 0.0))  # 0.6
    assert len(mem) == 2
    torch.testing.assert_close(mem.weights, torch.tensor([0.4, 0.6], dtype=torch.float64))
    # full: 0.2 + 0.5*0.2 = 0.3 <= 0.4 (the lowest) -> dropped
    assert not add(mem, [3], [-1], success=0.2, sig=(3.0, 0.0))
    # equal to the lowest (0.4) -> dropped too (must weigh strictly more)
    assert not add(mem, [4], [-1], success=0.4, sig=(4.0, 0.0))
    assert len(mem) == 2
    # 0.2 + 0.5*1.0 = 0.7 > 0.4 -> replaces slot 0 (weight 0.4)
    assert add(mem, [5], [-1], success=1.0, sig=(5.0, 0.0))
    assert len(mem) == 2
    torch.testing.assert_close(mem.weights, torch.tensor([0.7, 0.6], dtype=torch.float64))
    torch.testing.assert_close(mem.signatures[:, 0], torch.tensor([5.0, 2.0]))
    assert [int(t.states[0]) for t in mem.retrieve(torch.tensor([0.0, 0.0]), k=2)] == [2, 5]


def test_memory_retrieval_order():
    mem = TrajectoryMemory(capacity=10, retrieve_k=3)
    for i, sig in enumerate([(0.0, 0.0), (3.0, 4.0), (1.0, 0.0), (0.0, 2.0)]):
        add(mem, [i], [-1], sig=sig)
    # distances to (0, 0): 0, 5, 1, 2 -> nearest three are slots 0, 2, 3
    got = mem.retrieve(torch.tensor([0.0, 0.0]))
    assert [int(t.states[0]) for t in got] == [0, 2, 3]
    assert [t.distance for t in got] == pytest.approx([0.0, 1.0, 2.0])
    # distances to (3, 3): sqrt(18), 1, sqrt(13), sqrt(10) -> 1, 3, 2, 0
    got = mem.retrieve(torch.tensor([3.0, 3.0]), k=10)
    assert [int(t.states[0]) for t in got] == [1, 3, 2, 0]
    slots = mem.nearest(torch.tensor([[0.0, 0.0], [3.0, 3.0]]))
    torch.testing.assert_close(slots, torch.tensor([[0, 2, 3], [1, 3, 2]]))


def test_memory_retrieval_ties_keep_slot_order():
    mem = TrajectoryMemory(capacity=10, retrieve_k=2)
    for i, sig in enumerate([(2.0, 0.0), (-1.0, 0.0), (1.0, 0.0)]):
        add(mem, [i], [-1], sig=sig)
    # distances to (0, 0): 2, 1, 1 -> the tie between slots 1 and 2 keeps slot order
    assert [int(t.states[0]) for t in mem.retrieve(torch.tensor([0.0, 0.0]))] == [1, 2]


def test_memory_state_dict_roundtrip():
    mem = TrajectoryMemory(capacity=3, mu=(0.6, 0.2, 0.2), retrieve_k=2, replace="lighter")
    add(mem, [10, 11, 12], [RIGHT, RIGHT, -1], success=1.0, sig=(0.0, 1.0), eff=0.5, length=2.0)
    add(mem, [20, 21], [DOWN, -1], success=0.0, sig=(1.0, 1.0), cols=[0, 1])
    mem.recalls = 7
    state = roundtrip(mem.state_dict())
    for v in state.values():
        assert isinstance(v, (torch.Tensor, int, float))
    other = TrajectoryMemory(capacity=1)
    other.load_state_dict(state)
    assert len(other) == 2 and other.capacity == 3 and other.retrieve_k == 2 and other.recalls == 7
    assert other.replace == "lighter"
    assert other.mu == pytest.approx((0.6, 0.2, 0.2))
    torch.testing.assert_close(other.weights, mem.weights)
    q = torch.tensor([0.0, 1.0])
    for a, b in zip(mem.retrieve(q), other.retrieve(q)):
        assert torch.equal(a.states, b.states) and torch.equal(a.positions, b.positions)
        assert torch.equal(a.actions, b.actions) and a.weight == b.weight
    # the loaded memory still recalls: state 11 -> RIGHT
    assert recall1(other, 11, sig=(0.0, 1.0)) == (RIGHT, True)
    empty = TrajectoryMemory(2)
    empty.load_state_dict(roundtrip(TrajectoryMemory(5).state_dict()))
    assert len(empty) == 0 and empty.capacity == 5


# ----------------------------------------------------------------------------------------------
# Stagnation detector
# ----------------------------------------------------------------------------------------------


def run_detector(det, new_cells, keys):
    """Feed scripted per-step values (lists over steps of lists over B) and collect the outputs."""
    return [det.update(torch.tensor(n), torch.tensor(k)).tolist() for n, k in zip(new_cells, keys)]


def test_stagnation_no_new_cell_fires_at_window():
    det = StagnationDetector(batch=1, window=3, repeat_limit=5)
    # new cell, then 3 steps without one: since_new = 0, 1, 2, 3 -> fires at the 3rd
    new = [[True], [False], [False], [False], [False], [True]]
    out = run_detector(det, new, [[1], [2], [3], [4], [5], [6]])
    assert out == [[False], [False], [False], [True], [True], [False]]


def test_stagnation_repeated_transition_fires_at_count():
    det = StagnationDetector(batch=1, window=5, repeat_limit=2)
    keys = [[7], [8], [7], [9], [7]]  # 7 occurs 1, 1, 2, 2, 3 times -> 3 > 2 at the 5th step
    out = run_detector(det, [[True]] * 5, keys)
    assert out == [[False]] * 4 + [[True]]


def test_stagnation_repeats_slide_out_of_window():
    det = StagnationDetector(batch=1, window=5, repeat_limit=2)
    keys = [[7], [8], [9], [10], [11], [7], [7], [7]]
    # windows at steps 6, 7, 8: [8 9 10 11 7] (7 x1), [9 10 11 7 7] (x2), [10 11 7 7 7] (x3 > 2)
    out = run_detector(det, [[True]] * 8, keys)
    assert out == [[False]] * 7 + [[True]]


def test_stagnation_negative_keys_are_not_transitions():
    det = StagnationDetector(batch=1, window=4, repeat_limit=1)
    assert run_detector(det, [[True]] * 6, [[-1]] * 6) == [[False]] * 6


def test_stagnation_batched_and_reset():
    det = StagnationDetector(batch=3, window=2, repeat_limit=1)
    # env 0: no new cell; env 1: key 5 repeated; env 2: new cells and fresh keys
    new = [[False, True, True], [False, True, True]]
    keys = [[1, 5, 1], [2, 5, 2]]
    out = run_detector(det, new, keys)
    assert out == [[False, False, False], [True, True, False]]
    det.reset(torch.tensor([True, False, False]))
    # env 0 forgot its history (since_new 0 -> 1 < 2); env 1's window still holds 5, 5 -> now 5, 6
    out = det.update(torch.tensor([False, True, True]), torch.tensor([3, 6, 3]))
    assert out.tolist() == [False, False, False]
    det.reset()
    assert det.since_new.tolist() == [0, 0, 0] and bool((det.keys == -1).all())


def test_stagnation_state_dict_roundtrip():
    det = StagnationDetector(batch=2, window=3, repeat_limit=1)
    run_detector(det, [[False, True], [False, True]], [[1, 4], [2, 4]])
    other = StagnationDetector(batch=1, window=9, repeat_limit=9)
    state = roundtrip(det.state_dict())
    for v in state.values():
        assert isinstance(v, (torch.Tensor, int, float))
    other.load_state_dict(state)
    step = (torch.tensor([False, True]), torch.tensor([3, 9]))
    # env 0: since_new 3 >= 3; env 1: window [4, 4, 9] has key 4 twice > 1
    assert other.update(*step).tolist() == det.update(*step).tolist() == [True, True]


# ----------------------------------------------------------------------------------------------
# Recall (Algorithm 3)
# ----------------------------------------------------------------------------------------------


def recall_memory():
    mem = TrajectoryMemory(capacity=4, retrieve_k=3)
    # states 10 -> 11 -> 12 along row 0, moving right each time; the last step has no successor
    add(mem, [10, 11, 12], [RIGHT, RIGHT, -1], sig=(0.0, 0.0))
    return mem


BASE = dict(state=11, stagnating=True, free=[True, True, True, True])


@pytest.mark.parametrize(
    "case, fires",
    [
        ({}, True),
        ({"stagnating": False}, False),  # not stagnating
        ({"state": 99}, False),  # no exact state match
        ({"free": [True, True, True, False]}, False),  # right neighbour not free & unvisited
        ({"state": 12}, False),  # matches only the last step, which has no stored successor
    ],
)
def test_recall_fires_exactly_when_conditions_hold(case, fires):
    cfg = {**BASE, **case}
    mem = recall_memory()
    act, fired = recall_actions(
        mem,
        torch.tensor([cfg["state"]]),
        torch.tensor([cfg["stagnating"]]),
        torch.tensor([cfg["free"]]),
        torch.zeros(1, 2),
    )
    assert fired.tolist() == [fires]
    assert act.tolist() == [RIGHT if fires else -1]
    assert mem.recalls == int(fires)


def test_recall_batched_mixture_and_counter():
    mem = recall_memory()
    free = torch.ones(4, 4, dtype=torch.bool)
    free[3, RIGHT] = False
    act, fired = recall_actions(
        mem,
        torch.tensor([11, 11, 99, 10]),
        torch.tensor([True, False, True, True]),
        free,
        torch.zeros(4, 2),
    )
    assert fired.tolist() == [True, False, False, False]
    assert act.tolist() == [RIGHT, -1, -1, -1]
    all_free = torch.ones(4, 4, dtype=torch.bool)
    stag = torch.ones(4, dtype=torch.bool)
    recall_actions(mem, torch.tensor([10, 11, 0, 0]), stag, all_free, torch.zeros(4, 2))
    assert mem.recalls == 3  # 1 + 2


def test_recall_skips_bump_steps():
    mem = TrajectoryMemory(capacity=2)
    # step 0 bumps upwards (stays at state 5, same position); step 1 moves right to state 6
    add(mem, [5, 5, 6], [UP, RIGHT, -1], cols=[0, 0, 1])
    assert recall1(mem, 5, free=(True, False, False, True)) == (RIGHT, True)


def test_recall_first_match_vs_first_viable():
    mem = TrajectoryMemory(capacity=4, retrieve_k=2)
    add(mem, [11, 12], [LEFT, -1], sig=(0.0, 0.0))  # nearest: from 11 it went left
    add(mem, [11, 13], [RIGHT, -1], sig=(1.0, 0.0))  # second: from 11 it went right
    free = (False, False, False, True)  # only the right neighbour is free & unvisited
    assert recall1(mem, 11, free) == (-1, False)  # the first match (left) decides: no recall
    assert recall1(mem, 11, free, match="first_viable") == (RIGHT, True)
    # with the query nearer the second trajectory, the first match is the right move
    assert recall1(mem, 11, free, sig=(1.0, 0.0)) == (RIGHT, True)


def test_recall_first_step_within_trajectory():
    mem = TrajectoryMemory(capacity=1)
    # visits state 11 twice: first leaving downwards, later leaving right
    add(mem, [11, 21, 11, 12], [DOWN, UP, RIGHT, -1], cols=[0, 1, 2, 3])
    assert recall1(mem, 11) == (DOWN, True)


def test_recall_only_searches_retrieved_trajectories():
    mem = TrajectoryMemory(capacity=2, retrieve_k=1)
    add(mem, [1, 2], [RIGHT, -1], sig=(0.0, 0.0))
    add(mem, [11, 12], [RIGHT, -1], sig=(10.0, 0.0))
    # state 11 is only in the far trajectory, which is not among the k = 1 nearest to (0, 0)
    assert recall1(mem, 11, sig=(0.0, 0.0)) == (-1, False)
    assert recall1(mem, 11, sig=(9.0, 0.0)) == (RIGHT, True)


def test_recall_empty_memory():
    assert recall1(TrajectoryMemory(2), 1) == (-1, False)


# ----------------------------------------------------------------------------------------------
# MemoryRecallModule in a TensorDictSequential
# ----------------------------------------------------------------------------------------------


def make_policy(one_hot: bool):
    """A dummy Q-policy that always picks UP (integer or one-hot)."""
    if one_hot:
        fn = lambda s: torch.nn.functional.one_hot(torch.zeros_like(s), 4)  # noqa: E731
    else:
        fn = lambda s: torch.zeros_like(s)  # noqa: E731
    return TensorDictModule(fn, in_keys=["state"], out_keys=["action"])


def module_setup(batch=2, window=2, repeat_limit=10, one_hot=False, enabled=True):
    mem = TrajectoryMemory(capacity=2)
    add(mem, [5, 6], [RIGHT, -1])  # from state 5 the stored move is right
    det = StagnationDetector(batch, window=window, repeat_limit=repeat_limit)
    recall = MemoryRecallModule(mem, det, enabled=enabled)
    return mem, recall, TensorDictSequential(make_policy(one_hot), recall)


def step_td(batch=2, new_cell=None, state=5):
    td = TensorDict(
        {
            "state": torch.full((batch,), state, dtype=torch.long),
            "free_unvisited": torch.ones(batch, 4, dtype=torch.bool),
            "signature": torch.zeros(batch, 2),
        },
        batch_size=[batch],
    )
    if new_cell is not None:
        td["new_cell"] = torch.tensor(new_cell)
    return td


@pytest.mark.parametrize("one_hot", [False, True])
def test_module_overrides_action_on_stagnation(one_hot):
    mem, _, policy = module_setup(one_hot=one_hot)
    # env 0 never finds a new cell; env 1 always does. window 2: env 0 stagnates at the 2nd step
    out1 = policy(step_td(new_cell=[False, True]))
    out2 = policy(step_td(new_cell=[False, True]))
    assert out1["recalled"].tolist() == [False, False]
    assert out2["recalled"].tolist() == [True, False]
    if one_hot:
        assert out2["action"].shape == (2, 4)
        assert out2["action"].tolist() == [[0, 0, 0, 1], [1, 0, 0, 0]]  # RIGHT recalled, UP kept
        assert out1["action"].tolist() == [[1, 0, 0, 0], [1, 0, 0, 0]]
    else:
        assert out2["action"].tolist() == [RIGHT, UP]
        assert out1["action"].tolist() == [UP, UP]
    assert mem.recalls == 1


def test_module_repeated_transition_with_absent_new_cell():
    # new_cell absent -> treated as True, so only the repeat rule can fire. Keys: step 1 has no
    # previous transition (-1); steps 2, 3, 4 see 5*4 + UP = 20 once, twice, three times (> 2).
    _, _, policy = module_setup(batch=1, window=10, repeat_limit=2)
    recalled = [policy(step_td(batch=1))["recalled"].item() for _ in range(4)]
    assert recalled == [False, False, False, True]


def test_module_no_recall_without_matching_state():
    _, _, policy = module_setup(batch=1, window=1)
    out = policy(step_td(batch=1, new_cell=[False], state=42))  # stagnating, but 42 is not stored
    assert out["recalled"].tolist() == [False] and out["action"].tolist() == [UP]


def test_module_disabled_passes_through():
    mem, recall, policy = module_setup(batch=1, window=1, enabled=False)
    for _ in range(3):
        out = policy(step_td(batch=1, new_cell=[False]))
        assert out["recalled"].tolist() == [False] and out["action"].tolist() == [UP]
    assert mem.recalls == 0
    recall.enabled = True
    assert policy(step_td(batch=1, new_cell=[False]))["recalled"].tolist() == [True]


def test_module_is_init_resets_history():
    _, _, policy = module_setup(batch=1, window=2)
    policy(step_td(batch=1, new_cell=[False]))
    td = step_td(batch=1, new_cell=[False])
    td["is_init"] = torch.tensor([True])  # a reset in between: history forgotten, not stagnating
    assert policy(td)["recalled"].tolist() == [False]
    assert policy(step_td(batch=1, new_cell=[False]))["recalled"].tolist() == [False]
    assert policy(step_td(batch=1, new_cell=[False]))["recalled"].tolist() == [True]
