"""Tests for permqn.paper.rewards (Eqs 2-10) and the environment's reward assembly.

Every expected number is computed by hand; the arithmetic is in the comment beside it.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from permqn.common.config import RewardConfig
from permqn.common.errors import InputError
from permqn.paper.rewards import (
    coverage_reward,
    energy_lambda1,
    energy_lambda2,
    energy_reward,
    path_length_reward,
    periodic_coverage_reward,
    reward_terms,
    reward_weights,
    total_reward,
)

# Energy constants used throughout: a1 = 0.5, b1 = 0.1, c2 = 1, k = 10, n = 0.3.
E = dict(a1=0.5, b1=0.1, c2=1.0, k=10.0, n=0.3)
# Weight constants: k1 = 10, k2 = 0.1, n = 0.3, gamma = 0.1, epsilon = 0.05, eta = 0.
W = dict(k1=10.0, k2=0.1, n=0.3, gamma=0.1, epsilon=0.05, eta1=0.0, eta2=0.0, eta3=0.0)


# ----------------------------------------------------------------------------------------------
# Eq 2 (literal) and the periodic variant
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "s, decay, period, expected",
    [
        (0, 0.9, 50.0, 1.0),  # 0.9**0 * (1 + sin(0)/50) = 1
        (2, 0.9, 50.0, 0.81),  # 0.9**2 * (1 + sin(2 pi)/50) = 0.81 * 1
        (0.5, 0.9, 2.0, 1.4230249470757705),  # sqrt(0.9) * (1 + sin(pi/2)/2) = 0.9486833 * 1.5
        (1.5, 1.0, 4.0, 0.75),  # 1 * (1 + sin(3 pi/2)/4) = 1 - 0.25
    ],
)
def test_coverage_reward_values(s, decay, period, expected):
    assert coverage_reward(s, decay, period) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("s", [1, 3, 7, 50, 1000, 123457])
def test_literal_coverage_is_pure_decay_at_integer_steps(s):
    # sin(pi * s) = 0 at integer s, so Eq 2 reduces to decay**s: the modulation vanishes, exactly.
    assert coverage_reward(s, 0.999, 50.0) == 0.999**s
    st = torch.tensor([s], dtype=torch.float32)
    assert torch.equal(coverage_reward(st, 0.999, 50.0), 0.999**st)


@pytest.mark.parametrize(
    "s, decay, period, amplitude, expected",
    [
        (0, 0.9, 8.0, 0.5, 1.0),  # 0.9**0 * (1 + 0.5 sin(0))
        (2, 1.0, 8.0, 0.5, 1.5),  # 1 + 0.5 sin(2 pi 2/8) = 1 + 0.5 sin(pi/2)
        (6, 1.0, 8.0, 0.5, 0.5),  # 1 + 0.5 sin(2 pi 6/8) = 1 + 0.5 sin(3 pi/2)
        (4, 0.5, 8.0, 0.5, 0.0625),  # 0.5**4 * (1 + 0.5 sin(pi)) = 1/16
        (1, 0.9, 8.0, 0.2, 1.0272792206135786),  # 0.9 * (1 + 0.2 sin(pi/4)) = 0.9 * 1.1414214
    ],
)
def test_periodic_coverage_values(s, decay, period, amplitude, expected):
    got = periodic_coverage_reward(s, decay, period, amplitude)
    assert got == pytest.approx(expected, rel=1e-12)


def test_periodic_coverage_default_amplitude_is_half():
    # 1 + 0.5 * sin(2 pi * 5/20) = 1.5
    assert periodic_coverage_reward(5, 1.0, 20.0) == pytest.approx(1.5)


@pytest.mark.parametrize("period", [4.0, 10.0, 50.0])
def test_periodic_coverage_has_period_T(period):
    s = torch.arange(0, 200, dtype=torch.float64)
    decay = 0.99
    m = periodic_coverage_reward(s, decay, period) / decay**s  # the modulation alone
    m_shift = periodic_coverage_reward(s + period, decay, period) / decay ** (s + period)
    assert torch.allclose(m, m_shift, atol=1e-12)
    # Half a period is not a period: the sine flips, m(s + T/2) = 2 - m(s).
    m_half = periodic_coverage_reward(s + period / 2, decay, period) / decay ** (s + period / 2)
    assert torch.allclose(m_half, 2 - m, atol=1e-12)
    # Peak 1 + 0.5 at T/4, trough 1 - 0.5 at 3T/4.
    assert periodic_coverage_reward(period / 4, 1.0, period) == pytest.approx(1.5)
    assert periodic_coverage_reward(3 * period / 4, 1.0, period) == pytest.approx(0.5)


# ----------------------------------------------------------------------------------------------
# Eq 3
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "length, s, k, expected",
    [
        (1, 0, 100.0, 1.0),  # 1 * (1 + 0/100)
        (1, 100, 100.0, 1.5),  # 1 * (1 + 100/200)
        (3, 50, 100.0, 4.0),  # 3 * (1 + 50/150) = 3 * 4/3
        (2, 300, 100.0, 3.5),  # 2 * (1 + 300/400) = 2 * 1.75
        (0, 10, 100.0, 0.0),  # no move, no cost
    ],
)
def test_path_length_reward_values(length, s, k, expected):
    assert path_length_reward(length, s, k) == pytest.approx(expected, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# Eqs 4-6
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "p, a1, b1, expected",
    [(0.5, 0.5, 0.1, 0.35), (1.0, 2.0, -1.0, 1.0), (0.0, 0.5, 0.1, 0.1)],  # a1*p + b1
)
def test_energy_lambda1(p, a1, b1, expected):
    assert energy_lambda1(p, a1, b1) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "p, c2, k, n, expected",
    [
        (0.3, 1.0, 10.0, 0.3, 0.5),  # 1 / (1 + e^0)
        (0.2, 2.0, 10.0, 0.3, 0.5378828427399902),  # 2 / (1 + e^1) = 2 / 3.7182818
        (0.9, 1.0, 0.0, 0.3, 0.5),  # k = 0: 1 / (1 + e^0)
        (0.0, 1.0, 10.0, 0.3, 0.04742587317756678),  # 1 / (1 + e^3) = 1 / 21.0855369
    ],
)
def test_energy_lambda2(p, c2, k, n, expected):
    assert energy_lambda2(p, c2, k, n) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "p, expected",
    [
        # P >= n: exp(-3(1-P)) + (0.5 P + 0.1) P^2
        (1.0, 1.6),  # e^0 + 0.6 * 1
        (0.5, 0.3106301601484298),  # e^-1.5 + 0.35 * 0.25 = 0.2231302 + 0.0875
        (0.3, 0.1449564282529819),  # boundary P == n, upper branch: e^-2.1 + 0.25 * 0.09
        # P < n: exp(-3(1-P)) - 1/(1 + e^{-10(P-0.3)}) (1-P)^3
        (0.2, -0.046980054452024994),  # e^-2.4 - 0.2689414 * 0.512 = 0.0907180 - 0.1376980
        (0.0, 0.0023611951902971634),  # e^-3 - 0.0474259 * 1 = 0.0497871 - 0.0474259
    ],
)
def test_energy_reward_values(p, expected):
    assert energy_reward(p, **E) == pytest.approx(expected, rel=1e-12)


def test_energy_reward_boundary_uses_upper_branch_and_jumps():
    # n = 0.5, exactly representable, so P == n is exact in float32 too.
    # upper branch at 0.5: e^-1.5 + 0.35 * 0.25 = 0.3106302
    # lower branch at 0.5: e^-1.5 - (1 / (1 + e^0)) * 0.125 = 0.2231302 - 0.0625 = 0.1606302
    cfg = dict(a1=0.5, b1=0.1, c2=1.0, k=10.0, n=0.5)
    assert energy_reward(0.5, **cfg) == pytest.approx(0.3106301601484298, rel=1e-12)
    assert energy_reward(0.5 - 1e-12, **cfg) == pytest.approx(0.16063016014842982, rel=1e-9)
    p = torch.tensor([0.5, 0.5 - 1e-6, 0.75], dtype=torch.float64)
    got = energy_reward(p, **cfg)
    assert got[0].item() == pytest.approx(0.3106301601484298, rel=1e-12)
    assert got[1].item() == pytest.approx(0.16063016014842982, rel=1e-5)
    assert got[2].item() > got[0].item()  # upper branch increases with P


# ----------------------------------------------------------------------------------------------
# Eqs 7-10
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "p, overrides, expected",
    [
        # w1 = 1/(1 + e^{-10(1-0.3)}) = 1/1.000912; w2 = 0.1/(1 + e^-1); w3 = 0.1/(1 + 0.05)
        (1.0, {}, (0.9990889488055994, 0.07310585786300049, 0.09523809523809523)),
        # w1 = 1/(1 + e^0) = 0.5; w2 = 0.1/(1 + e^-0.3) = 0.1/1.7408182; w3 = 0.1/0.35
        (0.3, {}, (0.5, 0.0574442516811659, 0.28571428571428575)),
        # etas inside the denominators: w1 = 1/(1 + e^3 + 1); w2 = 0.1/(1 + 1 + 0.5);
        # w3 = 0.1/(0 + 0.05 + 0.05)
        (0.0, dict(eta1=1.0, eta2=0.5, eta3=0.05), (0.04527850074362907, 0.04, 1.0)),
    ],
)
def test_reward_weights_values(p, overrides, expected):
    got = reward_weights(p, **{**W, **overrides})
    assert got == pytest.approx(expected, rel=1e-12)


def test_w3_grows_as_battery_drains_and_is_inf_at_zero_denominator():
    # w3 = 0.1 / (P + 0.05): 0.0952 at P=1, 2.0 at P=0.
    p = torch.tensor([1.0, 0.5, 0.1, 0.0], dtype=torch.float64)
    w3 = reward_weights(p, **W)[2]
    assert torch.all(w3[1:] > w3[:-1])
    assert w3[-1].item() == pytest.approx(2.0)
    # epsilon = eta3 = 0 and P = 0: IEEE inf, for floats as for tensors (no ZeroDivisionError).
    args = {**W, "epsilon": 0.0}
    assert reward_weights(0.0, **args)[2] == math.inf
    assert reward_weights(torch.tensor([0.0]), **args)[2].item() == math.inf


@pytest.mark.parametrize(
    "args, expected",
    [
        ((1.0, 2.0, 3.0, 0.5, 0.25, -1.0), -2.0),  # 0.5*1 + 0.25*2 - 1*3
        ((0.0, 1.6, 1.0, 1.0, 0.1, 0.1), 0.26),  # 0 + 0.16 + 0.1
    ],
)
def test_total_reward(args, expected):
    assert total_reward(*args) == pytest.approx(expected, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# Floats and tensors agree; broadcasting; return kind
# ----------------------------------------------------------------------------------------------

CASES = [
    (coverage_reward, (0.5, 0.9, 2.0)),
    (periodic_coverage_reward, (3.0, 0.95, 10.0, 0.3)),
    (path_length_reward, (3.0, 50.0, 100.0)),
    (energy_lambda1, (0.4, 0.5, 0.1)),
    (energy_lambda2, (0.2, 1.0, 10.0, 0.3)),
    (energy_reward, (0.2, 0.5, 0.1, 1.0, 10.0, 0.3)),
    (energy_reward, (0.8, 0.5, 0.1, 1.0, 10.0, 0.3)),
    (total_reward, (1.0, 2.0, 3.0, 0.5, 0.25, -1.0)),
]


@pytest.mark.parametrize("fn, args", CASES)
@pytest.mark.parametrize("which", ["all", "first", "last"])
def test_float_and_tensor_agree(fn, args, which):
    expected = fn(*args)
    assert type(expected) is float
    idx = {"all": range(len(args)), "first": [0], "last": [len(args) - 1]}[which]
    targs = [torch.tensor(a, dtype=torch.float64) if i in idx else a for i, a in enumerate(args)]
    got = fn(*targs)
    assert isinstance(got, torch.Tensor)
    assert got.item() == pytest.approx(expected, rel=1e-12)


def test_reward_weights_float_and_tensor_agree():
    floats = reward_weights(0.6, **W)
    assert all(type(w) is float for w in floats)
    tensors = reward_weights(torch.tensor(0.6, dtype=torch.float64), **W)
    for f, t in zip(floats, tensors):
        assert isinstance(t, torch.Tensor)
        assert t.item() == pytest.approx(f, rel=1e-12)


def test_broadcasting_matches_elementwise_floats():
    p = torch.tensor([[0.1], [0.3], [0.9]], dtype=torch.float64)  # [3, 1]
    n = torch.tensor([0.2, 0.3, 0.5, 0.95], dtype=torch.float64)  # [4]
    got = energy_reward(p, 0.5, 0.1, 1.0, 10.0, n)
    assert got.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            want = energy_reward(p[i, 0].item(), 0.5, 0.1, 1.0, 10.0, n[j].item())
            assert got[i, j].item() == pytest.approx(want, rel=1e-12)


def test_integer_tensors_are_promoted_to_float():
    s = torch.tensor([0, 1, 2])  # long
    got = path_length_reward(torch.tensor([1, 1, 1]), s, 2.0)
    assert got.dtype == torch.get_default_dtype()
    # 1 * (1 + s/(2 + s)) = 1, 4/3, 1.5
    assert torch.allclose(got, torch.tensor([1.0, 4 / 3, 1.5]))
    assert torch.allclose(coverage_reward(s, 0.5, 4.0), torch.tensor([1.0, 0.5, 0.25]))


# ----------------------------------------------------------------------------------------------
# reward_terms: the environment's assembly
# ----------------------------------------------------------------------------------------------

# A config with round numbers: decay 0.5, K = 2, constant weights (1, 0.5, 0.25), path_sign -1.
BASE = RewardConfig(
    coverage_modulation="literal",
    decay_factor=0.5,
    period=4.0,
    path_length_mode="step",
    path_sign=-1.0,
    path_k=2.0,
    energy_mode="literal",
    a1=0.5,
    b1=0.1,
    c2=1.0,
    energy_k=10.0,
    n=0.3,
    energy_aware=False,
    k1=10.0,
    k2=0.1,
    weight_gamma=0.1,
    weight_epsilon=0.05,
    eta1=0.0,
    eta2=0.0,
    eta3=0.0,
    constant_weights=[1.0, 0.5, 0.25],
    revisit_penalty=0.1,
    bump_penalty=0.3,
    coverage_bonus=0.0,
    return_bonus=0.0,
    empty_battery_penalty=0.0,
)
E05 = 0.3106301601484298  # Eq 4 at P = 0.5: e^-1.5 + 0.35 * 0.25

DEFAULT_STEP = dict(
    new_cell=False, revisit=False, bump=False, step_count=2, path_length=2,
    p_battery=0.5, p_battery_prev=1.0, full_coverage=False, at_base=False, battery_empty=False,
)

TERMS_CASES = {
    # new cell at s = 2: r_cov = 0.5^2 = 0.25; r_path = 1 * (1 + 2/4) = 1.5;
    # reward = 1*0.25 + 0.5*0.3106302 - 0.25*1.5 = 0.0303151
    "new_cell": ({}, dict(new_cell=True),
                 dict(r_coverage=0.25, r_energy=E05, r_path=1.5, w1=1.0, w2=0.5, w3=0.25,
                      r_penalty=0.0, r_terminal=0.0, reward=0.030315080074214906)),
    # revisit: no coverage, moved so r_path = 1.5, penalty -0.1:
    # 0.5*0.3106302 - 0.375 - 0.1 = -0.3196849
    "revisit": ({}, dict(revisit=True),
                dict(r_coverage=0.0, r_energy=E05, r_path=1.5, r_penalty=-0.1,
                     reward=-0.31968491992578507)),
    # bump: no coverage, did not move so r_path = 0, penalty -0.3: 0.1553151 - 0.3 = -0.1446849
    "bump": ({}, dict(bump=True),
             dict(r_coverage=0.0, r_path=0.0, r_penalty=-0.3, reward=-0.14468491992578508)),
    # periodic Eq 2 at s = 1, T = 4: 0.5 * (1 + 0.5 sin(pi/2)) = 0.75; r_path = 1 + 1/3;
    # 0.75 + 0.1553151 - 0.25 * 4/3 = 0.5719817
    "periodic": (dict(coverage_modulation="periodic"), dict(new_cell=True, step_count=1),
                 dict(r_coverage=0.75, r_path=4 / 3, reward=0.5719817467408816)),
    # literal Eq 2 at s = 1 ignores T: 0.5^1 = 0.5
    "literal_s1": ({}, dict(new_cell=True, step_count=1), dict(r_coverage=0.5)),
    # cumulative PathLength 5 at s = 2: 5 * 1.5 = 7.5; 0.25 + 0.1553151 - 0.25*7.5 = -1.4696849
    "cumulative": (dict(path_length_mode="cumulative"), dict(new_cell=True, path_length=5),
                   dict(r_path=7.5, reward=-1.469684919925785)),
    # cumulative mode charges the path even on a bump (the robot stays, its path so far counts)
    "cumulative_bump": (dict(path_length_mode="cumulative"), dict(bump=True, path_length=4),
                        dict(r_path=6.0)),  # 4 * 1.5
    # delta energy: Eq4(0.5) - Eq4(1.0) = 0.3106302 - 1.6 = -1.2893698;
    # 0.25 + 0.5 * (-1.2893698) - 0.375 = -0.7696849
    "delta": (dict(energy_mode="delta"), dict(new_cell=True),
              dict(r_energy=-1.2893698398515703, reward=-0.7696849199257851)),
    # delta with no energy spent pays 0
    "delta_zero": (dict(energy_mode="delta"), dict(p_battery=0.7, p_battery_prev=0.7),
                   dict(r_energy=0.0)),
    # energy-aware weights at P = 1 (see test_reward_weights_values), Eq 4(1) = 1.6:
    # 0.9990889*0.25 + 0.0731059*1.6 - 0.0952381*1.5 = 0.2497722 + 0.1169694 - 0.1428571
    "energy_aware": (dict(energy_aware=True), dict(new_cell=True, p_battery=1.0),
                     dict(w1=0.9990889488055994, w2=0.07310585786300049, w3=0.09523809523809523,
                          r_energy=1.6, reward=0.22388446692505776)),
    # path_sign +1 makes the path a reward: 0.25 + 0.1553151 + 0.375 = 0.7803151
    "path_sign_plus": (dict(path_sign=1.0), dict(new_cell=True),
                       dict(r_path=1.5, reward=0.7803150800742149)),
}

TERMINAL = dict(coverage_bonus=10.0, return_bonus=5.0, empty_battery_penalty=20.0)
TERMINAL_CASES = {
    "full_at_base": (dict(full_coverage=True, at_base=True), 15.0),  # 10 + 5
    "full_away": (dict(full_coverage=True), 10.0),
    "at_base_only": (dict(at_base=True), 0.0),  # no return bonus without full coverage
    "empty": (dict(battery_empty=True), -20.0),
    "full_and_empty": (dict(full_coverage=True, battery_empty=True), -10.0),  # 10 - 20
    "none": ({}, 0.0),
}


def _batch(steps: list[dict]) -> dict[str, torch.Tensor]:
    """Stack per-robot dicts into the [B] tensors reward_terms takes (with the env's dtypes)."""
    dtypes = dict(step_count=torch.long, path_length=torch.long,
                  p_battery=torch.float32, p_battery_prev=torch.float32)
    return {
        key: torch.tensor([s[key] for s in steps], dtype=dtypes.get(key, torch.bool))
        for key in DEFAULT_STEP
    }


@pytest.mark.parametrize("name", list(TERMS_CASES))
def test_reward_terms_cases(name):
    overrides, step, expected = TERMS_CASES[name]
    cfg = dataclasses.replace(BASE, **overrides)
    out = reward_terms(cfg, **_batch([{**DEFAULT_STEP, **step}]))
    for key, value in expected.items():
        assert out[key].item() == pytest.approx(value, rel=1e-5, abs=1e-6), key


@pytest.mark.parametrize("name", list(TERMINAL_CASES))
def test_reward_terms_terminal(name):
    step, expected = TERMINAL_CASES[name]
    cfg = dataclasses.replace(BASE, **TERMINAL)
    # A bump step, so the non-terminal part is known: -0.1446849 (see the "bump" case).
    out = reward_terms(cfg, **_batch([{**DEFAULT_STEP, "bump": True, **step}]))
    assert out["r_terminal"].item() == pytest.approx(expected)
    assert out["reward"].item() == pytest.approx(-0.14468491992578508 + expected, rel=1e-5)


def test_terminal_terms_off_by_default():
    cfg = RewardConfig()
    step = {**DEFAULT_STEP, "full_coverage": True, "at_base": True, "battery_empty": True}
    assert reward_terms(cfg, **_batch([step]))["r_terminal"].item() == 0.0


def test_reward_terms_batch_is_elementwise():
    # One batch holding every hand-made step of the base config gives each its own result.
    names = ["new_cell", "revisit", "bump", "literal_s1"]
    steps = [{**DEFAULT_STEP, **TERMS_CASES[n][1]} for n in names]
    batch = reward_terms(BASE, **_batch(steps))
    assert set(batch) == {"r_coverage", "r_energy", "r_path", "w1", "w2", "w3",
                          "r_penalty", "r_terminal", "r_shaping", "reward"}
    for value in batch.values():
        assert value.shape == (len(names),) and value.dtype == torch.float32
    for i, step in enumerate(steps):
        single = reward_terms(BASE, **_batch([step]))
        for key in batch:
            assert batch[key][i].item() == pytest.approx(single[key].item(), rel=1e-6), key
    # The reward is Eq 7 (path signed) plus penalties plus terminal terms.
    recomposed = (batch["w1"] * batch["r_coverage"] + batch["w2"] * batch["r_energy"]
                  - batch["w3"] * batch["r_path"] + batch["r_penalty"] + batch["r_terminal"])
    assert torch.allclose(batch["reward"], recomposed)


def test_reward_terms_unbatched_scalars():
    inputs = {k: v.reshape(()) for k, v in _batch([{**DEFAULT_STEP, "new_cell": True}]).items()}
    out = reward_terms(BASE, **inputs)
    assert out["reward"].shape == ()
    assert out["reward"].item() == pytest.approx(0.030315080074214906, rel=1e-5)


@pytest.mark.parametrize(
    "field, value",
    [("coverage_modulation", "sine"), ("path_length_mode", "total"), ("energy_mode", "diff")],
)
def test_reward_terms_rejects_unknown_modes(field, value):
    cfg = dataclasses.replace(BASE, **{field: value})
    with pytest.raises(InputError, match=field):
        reward_terms(cfg, **_batch([DEFAULT_STEP]))


def test_reward_terms_rejects_wrong_number_of_constant_weights():
    cfg = dataclasses.replace(BASE, constant_weights=[1.0, 0.5])
    with pytest.raises(InputError, match="constant_weights"):
        reward_terms(cfg, **_batch([DEFAULT_STEP]))


# ---- distance-to-target shaping (ours) ----------------------------------------------------------

def test_guide_shaping_reward_hand_values():
    from permqn.paper.rewards import guide_shaping_reward

    # scale * (d_prev - d): a step closer pays +scale, a step away -scale, no progress 0.
    out = guide_shaping_reward(torch.tensor([5, 5, 5, 1, 0]), torch.tensor([4, 6, 5, 0, 0]), 0.1)
    assert out.tolist() == pytest.approx([0.1, -0.1, 0.0, 0.1, 0.0])
    # Telescoping: along any distance sequence the sum is scale * (d_0 - d_T).
    d = torch.tensor([7, 6, 7, 6, 5, 3, 4, 0])
    assert guide_shaping_reward(d[:-1], d[1:], 0.25).sum().item() == pytest.approx(0.25 * 7)


def test_reward_terms_adds_guide_shaping_only_when_on():
    step = _batch([DEFAULT_STEP, DEFAULT_STEP])
    dists = dict(guide_dist_prev=torch.tensor([3.0, 3.0]), guide_dist=torch.tensor([2.0, 4.0]))
    off = reward_terms(BASE, **step, **dists)
    assert off["r_shaping"].tolist() == [0.0, 0.0]
    on_cfg = dataclasses.replace(BASE, guide_shaping=0.5)
    on = reward_terms(on_cfg, **step, **dists)
    assert on["r_shaping"].tolist() == pytest.approx([0.5, -0.5])
    assert (on["reward"] - off["reward"]).tolist() == pytest.approx([0.5, -0.5])
    with pytest.raises(ValueError, match="guide_dist"):
        reward_terms(on_cfg, **step)
