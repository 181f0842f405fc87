"""Tests of permqn.paper.replay: Eqs 11-13, Algorithm 2, and the torchrl sampler / writer."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from permqn.common.errors import InputError
from permqn.paper.replay import _SumMinTree  # the sum tree itself, for exact boundary checks
from permqn.paper.replay import (
    NStepPrioritizer,
    PERMPrioritySampler,
    PERMReplayBuffer,
    PERMWriter,
    clip_priority,
    make_perm_replay_buffer,
    multi_step_return,
    perm_priority,
    window_returns,
)

N_DRAWS = 20_000


def assert_eq13_frequencies(index: torch.Tensor, priorities: list[float]) -> None:
    """Draw counts agree with P_i / sum_j P_j: chi-square p-value > 1e-6 and every count in 5 sigma."""
    p = torch.tensor(priorities, dtype=torch.float64)
    p = p / p.sum()
    n = index.numel()
    counts = torch.bincount(index, minlength=p.numel()).double()
    assert counts.numel() == p.numel()
    expected = n * p
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert stats.chi2.sf(chi2, df=p.numel() - 1) > 1e-6, (counts, expected)
    sigma = torch.sqrt(n * p * (1 - p))
    assert torch.all((counts - expected).abs() < 5 * sigma), (counts, expected)


# ----------------------------------------------------------------------------------------------
# Eqs 11-12
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, expected",
    [
        # (10/5 + 3) * 0.5**2 + 0.1 = 5 * 0.25 + 0.1 = 1.35
        ((10, 5, 3.0, 2, 0.5, 0.1), 1.35),
        # path length 0 -> 1: (1/1 + 0.5) * 0.9**0 + 0.01 = 1.51
        ((1, 0, 0.5, 0, 0.9, 0.01), 1.51),
        # (0/1 - 2) * 1 + 0.001 = -1.999 (Eq 11 literally: negative)
        ((0, 1, -2.0, 0, 0.7, 0.001), -1.999),
        # (6/4 + 0) * 0.8**3 + 0 ... epsilon 0.5: 1.5 * 0.512 + 0.5 = 1.268
        ((6, 4, 0.0, 3, 0.8, 0.5), 1.268),
    ],
)
def test_perm_priority_floats(args, expected):
    out = perm_priority(*args)
    assert isinstance(out, float)
    assert out == pytest.approx(expected)


def test_perm_priority_tensors_broadcast():
    # E = [4/2, 6/3, 0/1 (path 0 -> 1)] = [2, 2, 0]; R = [1, -1, 3]
    # decay 0.5 ** [0, 1, 2] = [1, 0.5, 0.25]; + eps 0.1
    # -> [3*1 + 0.1, 1*0.5 + 0.1, 3*0.25 + 0.1] = [3.1, 0.6, 0.85]
    out = perm_priority(
        torch.tensor([4, 6, 0]),
        torch.tensor([2, 3, 0]),
        torch.tensor([1.0, -1.0, 3.0]),
        torch.tensor([0, 1, 2]),
        0.5,
        0.1,
    )
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, torch.tensor([3.1, 0.6, 0.85]))


def test_clip_priority():
    assert clip_priority(-2.0, 0.01) == 0.01
    assert clip_priority(1e-9, 0.01) == 0.01
    assert clip_priority(0.5, 0.01) == 0.5
    out = clip_priority(torch.tensor([-1.0, 0.0, 2.0]), 0.1)
    torch.testing.assert_close(out, torch.tensor([0.1, 0.1, 2.0]))


def test_multi_step_return():
    # 1 + 0.5*2 + 0.25*4 = 3
    assert multi_step_return([1.0, 2.0, 4.0], 0.5) == pytest.approx(3.0)
    assert multi_step_return(7.0, 0.5) == 7.0
    # rows: [1, 2, 4] -> 3; [4, 0, 8] -> 4 + 0 + 0.25*8 = 6; last dimension only
    out = multi_step_return(torch.tensor([[1.0, 2.0, 4.0], [4.0, 0.0, 8.0]]), 0.5)
    torch.testing.assert_close(out, torch.tensor([3.0, 6.0]))
    # gamma 0: only the immediate reward
    assert multi_step_return([5.0, 100.0], 0.0) == 5.0


REWARDS = [1.0, 2.0, 4.0, 8.0, 16.0]
DONE = [False, False, True, False, False]


@pytest.mark.parametrize(
    "n, expected",
    [
        # n = 1: the rewards themselves
        (1, [1.0, 2.0, 4.0, 8.0, 16.0]),
        # n = 2: t0 1+0.5*2=2; t1 2+0.5*4=4; t2 4 (done, cut); t3 8+0.5*16=16; t4 16 (end)
        (2, [2.0, 4.0, 4.0, 16.0, 16.0]),
        # n = 3: t0 1+1+0.25*4=3; t1 2+2=4 (cut after the done at t2); t2 4; t3 16; t4 16
        (3, [3.0, 4.0, 4.0, 16.0, 16.0]),
        # n longer than T: same cuts as n = 3
        (10, [3.0, 4.0, 4.0, 16.0, 16.0]),
    ],
)
def test_window_returns_with_done(n, expected):
    out = window_returns(torch.tensor(REWARDS), torch.tensor(DONE), 0.5, n)
    torch.testing.assert_close(out, torch.tensor(expected))


def test_window_returns_batched():
    # row 0 as above (n=3); row 1 without done: t0 3; t1 2+2+2=6; t2 4+4+4=12; t3 16; t4 16
    rewards = torch.tensor([REWARDS, REWARDS])
    done = torch.tensor([DONE, [False] * 5])
    out = window_returns(rewards, done, 0.5, 3)
    torch.testing.assert_close(
        out, torch.tensor([[3.0, 4.0, 4.0, 16.0, 16.0], [3.0, 6.0, 12.0, 16.0, 16.0]])
    )


def test_window_returns_matches_multi_step_return():
    g = torch.Generator().manual_seed(3)
    rewards = torch.randn(4, 17, generator=g, dtype=torch.float64)
    done = torch.rand(4, 17, generator=g) < 0.15
    out = window_returns(rewards, done, 0.9, 4)
    for b in range(4):
        for t in range(17):
            end = min(t + 4, 17)
            hits = torch.nonzero(done[b, t:end]).reshape(-1)
            if hits.numel():
                end = t + int(hits[0]) + 1
            assert float(out[b, t]) == pytest.approx(
                float(multi_step_return(rewards[b, t:end], 0.9))
            )


def test_window_returns_rejects_bad_n():
    with pytest.raises(InputError):
        window_returns(torch.zeros(3), None, 0.9, 0)


# ----------------------------------------------------------------------------------------------
# NStepPrioritizer
# ----------------------------------------------------------------------------------------------


def test_nstep_prioritizer_release_and_done():
    pr = NStepPrioritizer(n=2, gamma=0.5, time_decay=0.5, epsilon=0.01)
    # (state, action, reward, next_state, done, explored, path_length, step_count)
    assert pr.push(0, 3, 1.0, 1, False, 1, 1, 1) == []
    out = pr.push(1, 3, 2.0, 2, False, 2, 2, 2)
    # t0: R = 1 + 0.5*2 = 2, E = 1/1 -> (1 + 2) * 0.5**1 + 0.01 = 1.51
    assert len(out) == 1
    assert out[0]["state"] == 0 and out[0]["next_state"] == 1 and out[0]["reward"] == 1.0
    assert out[0]["priority"] == pytest.approx(1.51)
    out = pr.push(2, 1, 4.0, 2, True, 2, 3, 3)
    # t1: R = 2 + 0.5*4 = 4, E = 2/2 = 1 -> 5 * 0.25 + 0.01 = 1.26
    # t2: R = 4 (episode ends), E = 2/3 -> (14/3) * 0.125 + 0.01 = 7/12 + 0.01
    assert [t["state"] for t in out] == [1, 2]
    assert out[0]["priority"] == pytest.approx(1.26)
    assert out[1]["priority"] == pytest.approx(7 / 12 + 0.01)
    assert out[1]["done"] is True
    assert len(pr) == 0 and pr.flush() == []


def test_nstep_prioritizer_flush_and_clip():
    pr = NStepPrioritizer(n=3, gamma=0.5, time_decay=1.0, epsilon=0.001)
    assert pr.push(0, 0, 1.0, 1, False, 0, 0, 0) == []
    assert pr.push(1, 0, -10.0, 2, False, 0, 0, 1) == []
    out = pr.flush()
    # t0: R = 1 - 5 = -4, E = 0 -> -4 + 0.001 < 0, clipped to 0.001; t1: -10 -> 0.001
    assert [t["priority"] for t in out] == [0.001, 0.001]
    buf = PERMReplayBuffer(4, epsilon=0.001)
    assert sum(buf.add(**t) for t in out) == 2


# ----------------------------------------------------------------------------------------------
# PERMReplayBuffer (tabular Algorithm 2)
# ----------------------------------------------------------------------------------------------


def _stored(buf: PERMReplayBuffer) -> dict[int, float]:
    state = buf.state_dict()
    size = state["size"]
    return {
        int(s): float(p) for s, p in zip(state["data"]["state"][:size], state["priority"][:size])
    }


def test_tabular_replacement_rule():
    buf = PERMReplayBuffer(3)
    for state, prio in [(10, 1.0), (11, 2.0), (12, 3.0)]:
        assert buf.add(state, 0, 0.0, state + 1, False, prio) == 1
    assert len(buf) == 3
    # lower than the minimum (1.0): dropped
    assert buf.add(13, 0, 0.0, 14, False, 0.5) == 0
    assert _stored(buf) == {10: 1.0, 11: 2.0, 12: 3.0}
    # higher than the minimum: replaces state 10 (priority 1.0)
    assert buf.add(14, 1, 0.0, 15, False, 2.5) == 1
    assert _stored(buf) == {14: 2.5, 11: 2.0, 12: 3.0}
    # equal to the minimum (2.0): not higher, dropped
    assert buf.add(15, 0, 0.0, 16, False, 2.0) == 0
    assert _stored(buf) == {14: 2.5, 11: 2.0, 12: 3.0}
    assert len(buf) == 3


def _sequential_reference(capacity, batches):
    """Algorithm 2 one transition at a time: the multiset of stored (id, priority)."""
    stored: list[tuple[float, int]] = []
    next_id = 0
    for batch in batches:
        for p in batch:
            if len(stored) < capacity:
                stored.append((p, next_id))
            else:
                low = min(range(len(stored)), key=lambda i: stored[i][0])
                if p > stored[low][0]:
                    stored[low] = (p, next_id)
            next_id += 1
    return sorted(p for p, _ in stored)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tabular_batch_add_equals_sequential(seed):
    g = torch.Generator().manual_seed(seed)
    capacity = 7
    # small integers: many ties
    batches = [torch.randint(1, 6, (int(b),), generator=g).double().tolist() for b in [3, 9, 1, 12, 5]]
    buf = PERMReplayBuffer(capacity)
    next_id = 0
    truth = {}
    for batch in batches:
        ids = torch.arange(next_id, next_id + len(batch))
        for i, p in zip(ids.tolist(), batch):
            truth[i] = p
        buf.add(ids, torch.zeros(len(batch), dtype=torch.long), torch.zeros(len(batch)), ids + 1,
                torch.zeros(len(batch), dtype=torch.bool), torch.tensor(batch))
        next_id += len(batch)
    stored = _stored(buf)
    assert sorted(stored.values()) == _sequential_reference(capacity, batches)
    assert all(truth[i] == p for i, p in stored.items())  # each state kept its own priority


def test_tabular_eq13_frequencies():
    buf = PERMReplayBuffer(4, generator=torch.Generator().manual_seed(0))
    buf.add(torch.arange(4), torch.zeros(4, dtype=torch.long), torch.zeros(4), torch.arange(4),
            torch.zeros(4, dtype=torch.bool), torch.tensor([1.0, 2.0, 3.0, 4.0]))
    # Eq 13: [1, 2, 3, 4] / 10
    expected = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    torch.testing.assert_close(buf.probabilities(), expected)
    index, probs, batch = buf.sample(N_DRAWS)
    assert_eq13_frequencies(index, [1.0, 2.0, 3.0, 4.0])
    torch.testing.assert_close(probs, (index + 1).double() / 10)
    assert torch.equal(batch["state"], index)
    torch.testing.assert_close(batch["priority"], (index + 1).double())


def test_tabular_clips_negative_and_rejects_nan():
    buf = PERMReplayBuffer(2, epsilon=0.01)
    buf.add(0, 0, 0.0, 1, False, -3.0)
    assert _stored(buf) == {0: 0.01}
    with pytest.raises(InputError):
        buf.add(1, 0, 0.0, 2, False, float("nan"))
    with pytest.raises(InputError):
        buf.add(torch.arange(2), 0, 0.0, 2, False, torch.tensor([1.0, 2.0]))  # action not a batch


def test_tabular_state_dict_round_trip(tmp_path):
    buf = PERMReplayBuffer(5)
    buf.add(torch.arange(5), torch.arange(5) % 4, torch.linspace(0, 1, 5), torch.arange(5) + 1,
            torch.tensor([False, False, False, False, True]), torch.tensor([1.0, 5.0, 2.0, 4.0, 3.0]))
    torch.save(buf.state_dict(), tmp_path / "buf.pt")
    other = PERMReplayBuffer(5)
    other.load_state_dict(torch.load(tmp_path / "buf.pt", weights_only=True))
    assert len(other) == 5
    a = buf.sample(50, torch.Generator().manual_seed(7))
    b = other.sample(50, torch.Generator().manual_seed(7))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    for key in PERMReplayBuffer.FIELDS:
        assert torch.equal(a[2][key], b[2][key])
    with pytest.raises(InputError):
        PERMReplayBuffer(4).load_state_dict(buf.state_dict())


def test_tabular_empty_sample_raises():
    with pytest.raises(RuntimeError):
        PERMReplayBuffer(3).sample(1)


# ----------------------------------------------------------------------------------------------
# torchrl sampler + writer
# ----------------------------------------------------------------------------------------------


def _data(priority, start=0):
    priority = torch.as_tensor(priority, dtype=torch.float32)
    ids = torch.arange(start, start + priority.numel())
    return TensorDict({"obs": ids, "priority": priority}, batch_size=[priority.numel()])


def _stored_rb(rb) -> dict[int, float]:
    data = rb[:]
    return {int(i): float(p) for i, p in zip(data["obs"], data["priority"])}


def test_sampler_eq13_frequencies_in_replay_buffer():
    prios = [1.0, 2.0, 3.0, 4.0, 10.0]
    rb = make_perm_replay_buffer(8, N_DRAWS, generator=torch.Generator().manual_seed(0))
    rb.extend(_data(prios))
    sample = rb.sample()
    index = sample["index"]
    assert torch.equal(sample["obs"], index)
    assert_eq13_frequencies(index, prios)
    # info["probability"] = P_i / 20
    torch.testing.assert_close(sample["probability"], torch.tensor(prios)[index] / 20.0)
    assert "priority_weight" not in sample.keys()
    assert rb._sampler.total_priority == pytest.approx(20.0)


@pytest.mark.parametrize("storage", ["lazy_tensor", "lazy_memmap"])
def test_writer_replacement_when_full(storage):
    rb = make_perm_replay_buffer(4, 2, storage=storage)
    rb.extend(_data([1.0, 2.0, 3.0, 4.0]))
    # 0.5 < min 1: dropped; 5 replaces id 0 (1.0); 2.5 then replaces id 1 (2.0)
    index = rb.extend(_data([0.5, 5.0, 2.5], start=4))
    assert index.tolist() == [-1, 0, 1]
    assert len(rb) == 4
    assert _stored_rb(rb) == {5: 5.0, 6: 2.5, 2: 3.0, 3: 4.0}
    # the tree follows the overwrites: leaves = stored priorities, sum 5 + 2.5 + 3 + 4
    torch.testing.assert_close(
        rb._sampler.priorities(torch.arange(4)), rb[:]["priority"].double()
    )
    assert rb._sampler.total_priority == pytest.approx(14.5)
    # equal to the minimum (2.5): dropped
    assert rb.extend(_data([2.5], start=7)).tolist() == [-1]
    # single add goes through the same rule
    assert rb.add(_data([9.0], start=8)[0]) == 1
    assert _stored_rb(rb) == {5: 5.0, 8: 9.0, 2: 3.0, 3: 4.0}
    assert rb._sampler.total_priority == pytest.approx(21.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_writer_batches_equal_sequential(seed):
    g = torch.Generator().manual_seed(seed)
    capacity = 6
    batches = [torch.randint(1, 5, (int(b),), generator=g).double().tolist() for b in [4, 8, 2, 11]]
    rb = make_perm_replay_buffer(capacity, 2)
    start = 0
    for batch in batches:
        rb.extend(_data(batch, start))
        start += len(batch)
    stored = _stored_rb(rb)
    assert sorted(stored.values()) == _sequential_reference(capacity, batches)
    truth = {i: p for i, p in enumerate(p for b in batches for p in b)}
    assert all(truth[i] == p for i, p in stored.items())
    leaves = rb._sampler.priorities(torch.arange(capacity))
    torch.testing.assert_close(leaves, rb[:]["priority"].double())


def test_sampler_with_round_robin_writer_follows_overwrites():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(3), sampler=PERMPrioritySampler(3), batch_size=2
    )
    rb.extend(_data([1.0, 2.0, 3.0]))
    rb.extend(_data([7.0], start=3))  # ring buffer: overwrites slot 0
    torch.testing.assert_close(
        rb._sampler.priorities(torch.arange(3)), torch.tensor([7.0, 2.0, 3.0], dtype=torch.float64)
    )
    assert rb._sampler.total_priority == pytest.approx(12.0)


def test_sampler_clips_nonpositive_priorities():
    rb = make_perm_replay_buffer(3, 2, epsilon=0.01)
    rb.extend(_data([-2.0, 0.0, 1.0]))
    torch.testing.assert_close(
        rb._sampler.priorities(torch.arange(3)), torch.tensor([0.01, 0.01, 1.0], dtype=torch.float64)
    )


def test_sampler_missing_priority_key():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(3), sampler=PERMPrioritySampler(3))
    with pytest.raises(KeyError):
        rb.extend(TensorDict({"obs": torch.arange(2)}, batch_size=[2]))


def _filled(capacity=16, seed=0, **opts):
    rb = make_perm_replay_buffer(capacity, 4096, generator=torch.Generator().manual_seed(seed), **opts)
    g = torch.Generator().manual_seed(100 + seed)
    for start in range(0, 40, 10):  # 40 transitions into 16 slots: replacements happen
        rb.extend(_data(torch.rand(10, generator=g) * 5, start))
    return rb


def test_rb_state_dict_round_trip(tmp_path):
    rb = _filled(td_error_mix=0.5)
    rb.update_priority(torch.tensor([0, 3]), torch.tensor([[2.0], [-1.0]]))
    torch.save(rb.state_dict(), tmp_path / "rb.pt")
    other = make_perm_replay_buffer(16, 4096, td_error_mix=0.5)
    other.load_state_dict(torch.load(tmp_path / "rb.pt", weights_only=True))
    assert other._sampler.total_priority == pytest.approx(rb._sampler.total_priority)
    torch.testing.assert_close(other._sampler.priorities(), rb._sampler.priorities())
    assert _stored_rb(other) == _stored_rb(rb)
    # the buffer's RNG state travels too: identical draws
    a, b = rb.sample(), other.sample()
    assert torch.equal(a["index"], b["index"])
    assert torch.equal(a["obs"], b["obs"])
    # the writer state too: the same next replacement
    new = _data([4.9, 0.0], start=100)
    assert torch.equal(rb.extend(new.clone()), other.extend(new.clone()))
    assert _stored_rb(other) == _stored_rb(rb)


def test_rb_dumps_loads(tmp_path):
    rb = _filled(seed=1)
    rb.dumps(tmp_path / "rb")
    other = make_perm_replay_buffer(16, 4096)
    other.loads(tmp_path / "rb")
    assert _stored_rb(other) == _stored_rb(rb)
    torch.testing.assert_close(other._sampler.priorities(), rb._sampler.priorities())
    prios = rb._sampler.priorities(torch.arange(16)).tolist()
    other.set_rng(torch.Generator().manual_seed(5))
    index = torch.cat([other.sample()["index"] for _ in range(5)])  # 5 * 4096 draws
    assert_eq13_frequencies(index, prios)


def test_sampler_dumps_loads_alone(tmp_path):
    rb = _filled(seed=2)
    rb._sampler.dumps(tmp_path / "s")
    sampler = PERMPrioritySampler(16)
    sampler.loads(tmp_path / "s")
    torch.testing.assert_close(sampler.priorities(), rb._sampler.priorities())
    assert sampler.total_priority == pytest.approx(rb._sampler.total_priority)
    with pytest.raises(RuntimeError):
        PERMPrioritySampler(8).loads(tmp_path / "s")


@pytest.mark.parametrize(
    "mix, expected",
    [
        # priorities [1, 2], |td| [2, 4]: off -> [1, 2]; 0.5 -> [1 + 1, 2 + 2] = [2, 4]
        (0.0, [1.0, 2.0]),
        (0.5, [2.0, 4.0]),
    ],
)
def test_td_error_mix(mix, expected):
    gen = torch.Generator().manual_seed(1)
    rb = make_perm_replay_buffer(2, N_DRAWS, td_error_mix=mix, generator=gen)
    rb.extend(_data([1.0, 2.0]))
    rb.update_priority(torch.tensor([0, 1]), torch.tensor([[2.0], [-4.0]]))  # DQNLoss shape (B, 1)
    leaves = rb._sampler.priorities(torch.arange(2))
    torch.testing.assert_close(leaves, torch.tensor(expected, dtype=torch.float64))
    index = rb.sample()["index"]
    assert_eq13_frequencies(index, expected)
    # the writer ranks by the paper priority: 3 replaces id 0 (priority 1); its TD error is reset
    assert rb.extend(_data([3.0], start=2)).tolist() == [0]
    expected_after = [3.0, expected[1]]
    torch.testing.assert_close(
        rb._sampler.priorities(torch.arange(2)), torch.tensor(expected_after, dtype=torch.float64)
    )


def test_importance_weights_option():
    rb = make_perm_replay_buffer(4, 256, importance_weights=True, beta=0.5,
                                 generator=torch.Generator().manual_seed(2))
    rb.extend(_data([1.0, 2.0, 4.0]))
    sample = rb.sample()
    # (p_i / p_min) ** -0.5: [1, 1/sqrt(2), 1/2]
    table = torch.tensor([1.0, 1 / math.sqrt(2), 0.5])
    torch.testing.assert_close(sample["priority_weight"], table[sample["index"]])
    # probabilities [1, 2, 4] / 7
    torch.testing.assert_close(sample["probability"], torch.tensor([1.0, 2.0, 4.0])[sample["index"]] / 7)


def test_sampler_empty_and_bad_options():
    rb = make_perm_replay_buffer(4, 2)
    with pytest.raises(RuntimeError):
        rb.sample()
    with pytest.raises(InputError):
        PERMPrioritySampler(4, epsilon=0.0)
    with pytest.raises(InputError):
        PERMPrioritySampler(4, td_error_mix=-1.0)
    with pytest.raises(InputError):
        make_perm_replay_buffer(4, 2, storage="nope")
    with pytest.raises(ValueError):
        TensorDictReplayBuffer(storage=LazyTensorStorage(4, ndim=2), writer=PERMWriter(),
                               sampler=PERMPrioritySampler(4))


def test_empty_resets_everything():
    rb = _filled()
    rb.empty()
    assert len(rb) == 0 and rb._sampler.total_priority == 0.0
    rb.extend(_data([2.0, 3.0]))
    assert rb._sampler.total_priority == pytest.approx(5.0)
    assert _stored_rb(rb) == {0: 2.0, 1: 3.0}


def test_sum_tree_prefix_search_boundaries():
    # 13 leaves (padded to 16): priorities 1, 2, 3 at leaves 0, 1, 2; prefix sums 0 | 1 | 3 | 6
    tree = _SumMinTree(13)
    tree.set(torch.tensor([0, 1, 2]), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64),
             torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert tree.total == 6.0 and tree.minimum == 1.0
    mass = torch.tensor([0.0, 0.999, 1.0, 2.999, 3.0, 5.999], dtype=torch.float64)
    assert tree.find(mass).tolist() == [0, 0, 1, 1, 2, 2]
    # round-off past the total never lands on an empty leaf
    assert tree.find(torch.tensor([6.0, 7.0], dtype=torch.float64)).tolist() == [2, 2]
    # an update replaces (not adds to) a leaf and the root follows: 1 + 0.5 + 3
    half = torch.tensor([0.5], dtype=torch.float64)
    tree.set(torch.tensor([1]), half, half)
    assert tree.total == 4.5 and tree.minimum == 0.5
    assert tree.find(torch.tensor([1.2, 1.5], dtype=torch.float64)).tolist() == [1, 2]
