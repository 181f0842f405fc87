"""The paper's multi-objective reward (Eqs 2-10) and the environment's reward assembly.

The pure functions (:func:`coverage_reward`, :func:`path_length_reward`, :func:`energy_reward`,
:func:`reward_weights`, :func:`total_reward`, and the pieces :func:`energy_lambda1`,
:func:`energy_lambda2`) implement the printed equations literally. Each accepts Python numbers or
torch tensors (broadcasting against each other) and returns a Python ``float`` when every input is a
number, else a tensor. Integer and bool tensors are promoted to the default float dtype. As in IEEE
arithmetic, a division by zero gives ``inf`` or ``nan`` for floats as it does for tensors.

:func:`periodic_coverage_reward` is our variant of Eq 2 in which the period ``T`` really is the
period: printed Eq 2 evaluates ``sin(pi * StepCount)``, which is 0 at every integer step count, so
its modulation vanishes.

:func:`reward_terms` is what :class:`permqn.envs.coverage.CoverageEnv` calls every step: it feeds the pure
functions according to a :class:`permqn.common.config.RewardConfig` and adds the revisit / bump penalties and
the optional terminal terms. ``docs/research/reward.md`` documents every choice. All default parameter values
are ours: the paper's parameter tables (Tables 1-2) are not in the text we implement.
"""

from __future__ import annotations

import math
from typing import Optional, Union

import torch
from torch import Tensor

from permqn.common.errors import InputError

Number = Union[int, float]
Scalar = Union[int, float, Tensor]

__all__ = [
    "coverage_reward",
    "periodic_coverage_reward",
    "path_length_reward",
    "energy_lambda1",
    "energy_lambda2",
    "energy_reward",
    "reward_weights",
    "total_reward",
    "reward_terms",
]


# ----------------------------------------------------------------------------------------------
# Float-or-tensor helpers
# ----------------------------------------------------------------------------------------------


def _f(x: Scalar) -> Scalar:
    """Promote integer/bool tensors to the default float dtype; leave everything else as is."""
    if isinstance(x, Tensor) and not (x.is_floating_point() or x.is_complex()):
        return x.to(torch.get_default_dtype())
    return x


def _exp(x: Scalar) -> Scalar:
    if isinstance(x, Tensor):
        return torch.exp(x)
    try:
        return math.exp(x)
    except OverflowError:  # torch gives inf here; so do we
        return math.inf


def _div(a: Scalar, b: Scalar) -> Scalar:
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        return a / b
    if b == 0:  # IEEE semantics instead of ZeroDivisionError, matching tensors
        if a == 0 or math.isnan(a):
            return math.nan
        return math.copysign(math.inf, a) * math.copysign(1.0, b)
    return a / b


def _sin_pi(x: Scalar) -> Scalar:
    """``sin(pi * x)`` with exact argument reduction.

    ``sin(pi * x)`` evaluated naively is off by rounding (``math.sin(math.pi * 3)`` is 3.7e-16, and in
    float32 at x = 1000 the error is ~1e-4). Reducing ``x`` to [-1/2, 1/2] first makes the result
    exactly 0 at integers and exactly +-1 at half-integers, as the formula mathematically is.
    """
    if isinstance(x, Tensor):
        r = x - 2.0 * torch.round(x / 2.0)  # in [-1, 1]
        r = torch.where(r > 0.5, 1.0 - r, r)  # sin(pi r) = sin(pi (1 - r))
        r = torch.where(r < -0.5, -1.0 - r, r)  # sin(pi r) = sin(pi (-1 - r))
        return torch.sin(math.pi * r)
    if math.isinf(x) or math.isnan(x):
        return math.nan
    r = x - 2.0 * round(x / 2.0)
    if r > 0.5:
        r = 1.0 - r
    elif r < -0.5:
        r = -1.0 - r
    return math.sin(math.pi * r)


def _where(cond: Union[bool, Tensor], a: Scalar, b: Scalar) -> Scalar:
    tensors = [t for t in (cond, a, b) if isinstance(t, Tensor)]
    if not tensors:
        return a if cond else b
    if not isinstance(cond, Tensor):
        cond = torch.tensor(bool(cond), device=tensors[0].device)
    return torch.where(cond, a, b)


def _out(x: Scalar) -> Scalar:
    """Python numbers come back as ``float``; tensors unchanged."""
    return x if isinstance(x, Tensor) else float(x)


# ----------------------------------------------------------------------------------------------
# Eq 2: coverage reward
# ----------------------------------------------------------------------------------------------


def coverage_reward(step_count: Scalar, decay_factor: Scalar, period: Scalar) -> Scalar:
    """Coverage reward, Eq 2, as printed.

    ``R_coverage = DecayFactor ** StepCount * (1 + sin(pi * StepCount) / T)``

    For an integer ``StepCount`` the term ``sin(pi * StepCount)`` is 0, so this equals
    ``DecayFactor ** StepCount``: the "sinusoidal modulation" the paper describes vanishes. We keep
    the printed form (the fidelity default, ``coverage_modulation: literal``) and offer
    :func:`periodic_coverage_reward`. The sine is evaluated with exact argument reduction, so the
    result is exactly ``DecayFactor ** StepCount`` at integers rather than off by rounding.

    Args:
        step_count: StepCount, the number of actions taken so far in the episode.
        decay_factor: DecayFactor, in (0, 1]; the reward for a new cell decays geometrically with time.
        period: T, the paper's "periodicity of the sinusoidal modulation" (here only a divisor).

    Returns:
        ``R_coverage``, a float or a tensor of the broadcast shape.
    """
    s = _f(step_count)
    return _out(_f(decay_factor) ** s * (1.0 + _div(_sin_pi(s), _f(period))))


def periodic_coverage_reward(
    step_count: Scalar, decay_factor: Scalar, period: Scalar, amplitude: Scalar = 0.5
) -> Scalar:
    """Coverage reward, our periodic variant of Eq 2 (``coverage_modulation: periodic``).

    ``R_coverage = DecayFactor ** StepCount * (1 + amplitude * sin(2 * pi * StepCount / T))``

    The paper says T "defines the periodicity of the sinusoidal modulation" and that the modulation
    "periodically amplifies or attenuates" the incentive to explore, but printed Eq 2's
    ``sin(pi * StepCount) / T`` is 0 at every integer step. This form does what the text describes:
    the modulation has period exactly T steps and a relative swing of ``+-amplitude`` (default 0.5,
    ours: strong enough to matter, small enough that the reward for a new cell stays positive).

    Args:
        step_count: StepCount, the number of actions taken so far in the episode.
        decay_factor: DecayFactor, in (0, 1].
        period: T, the period of the modulation in steps (nonzero).
        amplitude: relative amplitude of the modulation; below 1 keeps the reward positive.

    Returns:
        ``R_coverage``, a float or a tensor of the broadcast shape.
    """
    s = _f(step_count)
    phase = _div(2.0 * s, _f(period))  # sin(2 pi s / T) = sin(pi * phase)
    return _out(_f(decay_factor) ** s * (1.0 + _f(amplitude) * _sin_pi(phase)))


# ----------------------------------------------------------------------------------------------
# Eq 3: path length reward
# ----------------------------------------------------------------------------------------------


def path_length_reward(path_length: Scalar, step_count: Scalar, k: Scalar) -> Scalar:
    """Path length reward, Eq 3.

    ``R_path_length = PathLength * (1 + StepCount / (K + StepCount))``

    The factor grows from 1 (at StepCount = 0) towards 2 as the episode goes on, so the same path
    costs more late in the episode. The paper calls it a penalty term but prints it positive; the
    sign with which it enters Eq 7 is the environment's choice (``RewardConfig.path_sign``).

    Args:
        path_length: PathLength (the move just made, or the cumulative length: the env's choice).
        step_count: StepCount, the number of actions taken so far in the episode.
        k: K, the regulatory factor: the step count at which the factor reaches 1.5.

    Returns:
        ``R_path_length``, a float or a tensor of the broadcast shape.
    """
    s = _f(step_count)
    return _out(_f(path_length) * (1.0 + _div(s, _f(k) + s)))


# ----------------------------------------------------------------------------------------------
# Eqs 4-6: energy reward
# ----------------------------------------------------------------------------------------------


def energy_lambda1(p: Scalar, a1: Scalar, b1: Scalar) -> Scalar:
    """Energy reward amplitude, Eq 5.

    ``lambda_1 = a_1 * P_battery + b_1``

    Args:
        p: P_battery, the remaining energy fraction in [0, 1].
        a1: a_1, slope (constant).
        b1: b_1, offset (constant).

    Returns:
        ``lambda_1``, a float or a tensor of the broadcast shape.
    """
    return _out(_f(a1) * _f(p) + _f(b1))


def energy_lambda2(p: Scalar, c2: Scalar, k: Scalar, n: Scalar) -> Scalar:
    """Energy penalty amplitude, Eq 6.

    ``lambda_2 = c_2 / (1 + exp(-k * (P_battery - n)))``

    A logistic in the battery level centred on the threshold n. Note that it is used (Eq 4) only for
    ``P_battery < n``, where it is below ``c_2 / 2`` and shrinks as the battery drains.

    Args:
        p: P_battery, the remaining energy fraction in [0, 1].
        c2: c_2, the amplitude (constant).
        k: k, the steepness of the logistic.
        n: n, the battery threshold.

    Returns:
        ``lambda_2``, a float or a tensor of the broadcast shape.
    """
    return _out(_div(_f(c2), 1.0 + _exp(-_f(k) * (_f(p) - _f(n)))))


def energy_reward(
    p_battery: Scalar, a1: Scalar, b1: Scalar, c2: Scalar, k: Scalar, n: Scalar
) -> Scalar:
    """Energy reward, Eq 4 (with lambda_1 from Eq 5 and lambda_2 from Eq 6).

    ``R_energy = exp(-3 (1 - P_battery)) + lambda_1 * P_battery**2``   if ``P_battery >= n``

    ``R_energy = exp(-3 (1 - P_battery)) - lambda_2 * (1 - P_battery)**3``   if ``P_battery < n``

    The boundary ``P_battery == n`` takes the first branch, as printed. The two branches do not meet
    at n (the function jumps down by ``lambda_1 n^2 + lambda_2 (1 - n)^3`` there), and with
    non-negative constants the value is positive above n: paid every step, it rewards staying alive
    (see ``docs/research/reward.md``).

    Args:
        p_battery: P_battery, the remaining energy fraction in [0, 1].
        a1: a_1 of Eq 5.
        b1: b_1 of Eq 5.
        c2: c_2 of Eq 6.
        k: k of Eq 6.
        n: n, the battery threshold that selects the branch.

    Returns:
        ``R_energy``, a float or a tensor of the broadcast shape.
    """
    p = _f(p_battery)
    base = _exp(-3.0 * (1.0 - p))
    high = base + energy_lambda1(p, a1, b1) * p**2
    low = base - energy_lambda2(p, c2, k, n) * (1.0 - p) ** 3
    return _out(_where(p >= _f(n), high, low))


# ----------------------------------------------------------------------------------------------
# Eqs 7-10: weights and total
# ----------------------------------------------------------------------------------------------


def reward_weights(
    p_battery: Scalar,
    k1: Scalar,
    k2: Scalar,
    n: Scalar,
    gamma: Scalar,
    epsilon: Scalar,
    eta1: Scalar,
    eta2: Scalar,
    eta3: Scalar,
) -> tuple[Scalar, Scalar, Scalar]:
    """Battery-dependent weights of Eq 7, Eqs 8-10.

    ``w_1 = 1 / (1 + exp(-k_1 (P_battery - n)) + eta_1)``   (Eq 8)

    ``w_2 = k_2 / (1 + exp(-P_battery) + eta_2)``   (Eq 9)

    ``w_3 = gamma / (P_battery + epsilon + eta_3)``   (Eq 10)

    The offsets eta sit inside the denominators, as printed. ``w_1`` (coverage) falls from ~1 to ~0
    as the battery crosses n; ``w_2`` (energy) varies only between ``k_2/2`` and ``k_2/(1+1/e)``;
    ``w_3`` (path) grows as the battery drains, to ``gamma / (epsilon + eta_3)`` at an empty battery
    (infinite if that denominator is 0).

    Args:
        p_battery: P_battery, the remaining energy fraction in [0, 1].
        k1: k_1 of Eq 8, steepness of the coverage weight's logistic.
        k2: k_2 of Eq 9, scale of the energy weight.
        n: n, the battery threshold (the same n as Eqs 4 and 6).
        gamma: gamma of Eq 10 (a scale, not the discount factor).
        epsilon: epsilon of Eq 10, keeps the denominator away from 0.
        eta1: eta_1 of Eq 8.
        eta2: eta_2 of Eq 9.
        eta3: eta_3 of Eq 10.

    Returns:
        ``(w_1, w_2, w_3)``, floats or tensors of the broadcast shape.
    """
    p = _f(p_battery)
    w1 = _div(1.0, 1.0 + _exp(-_f(k1) * (p - _f(n))) + _f(eta1))
    w2 = _div(_f(k2), 1.0 + _exp(-p) + _f(eta2))
    w3 = _div(_f(gamma), p + _f(epsilon) + _f(eta3))
    return _out(w1), _out(w2), _out(w3)


def total_reward(
    r_coverage: Scalar,
    r_energy: Scalar,
    r_path: Scalar,
    w1: Scalar,
    w2: Scalar,
    w3: Scalar,
) -> Scalar:
    """Total reward, Eq 7.

    ``R_total = w_1 R_coverage + w_2 R_energy + w_3 R_path_length``

    Args:
        r_coverage: R_coverage (Eq 2).
        r_energy: R_energy (Eq 4).
        r_path: R_path_length (Eq 3), already signed if it is to act as a cost.
        w1: w_1 (Eq 8).
        w2: w_2 (Eq 9).
        w3: w_3 (Eq 10).

    Returns:
        ``R_total``, a float or a tensor of the broadcast shape.
    """
    return _out(
        _f(w1) * _f(r_coverage) + _f(w2) * _f(r_energy) + _f(w3) * _f(r_path)
    )


# ----------------------------------------------------------------------------------------------
# The environment's assembly
# ----------------------------------------------------------------------------------------------

_CHOICES = {
    "coverage_modulation": ("literal", "periodic"),
    "path_length_mode": ("step", "cumulative"),
    "energy_mode": ("literal", "delta"),
}


def check_config(cfg) -> None:
    """Raise :class:`permqn.common.errors.InputError` for an unknown mode or a ``constant_weights`` not 3 long."""
    for key, allowed in _CHOICES.items():
        value = getattr(cfg, key)
        if value not in allowed:
            raise InputError(f"reward.{key}", f"{value!r} is not one of {list(allowed)}")
    if not cfg.energy_aware and len(cfg.constant_weights) != 3:
        raise InputError(
            "reward.constant_weights",
            f"expected 3 weights [w1, w2, w3], got {list(cfg.constant_weights)!r}",
        )


def guide_shaping_reward(dist_prev: Tensor, dist: Tensor, scale: float) -> Tensor:
    """Distance-to-target shaping (ours, not in the paper): ``scale * (dist_prev - dist)``.

    Potential-based shaping (Ng, Harada and Russell, 1999) with the potential
    ``Phi(s) = -scale * d(s)``, ``d`` = the known-map path length from the robot to its nearest unknown
    or unvisited known-free cell (0 once nothing is left; :meth:`permqn.envs.coverage.CoverageEnv.guide_moves`),
    and a discount of 1: it pays ``+scale`` for a step towards the nearest target and ``-scale`` for a
    step away, and over an episode it sums to ``scale * (d(start) - d(end))``, so it does not change
    which policies are optimal for the undiscounted return. It turns "walk to a far pocket" from a
    long-horizon credit-assignment problem into an immediate signal.

    Args:
        dist_prev: ``d`` before the step.
        dist: ``d`` after the step.
        scale: reward per cell of progress (``RewardConfig.guide_shaping``).
    """
    return float(scale) * (torch.as_tensor(dist_prev, dtype=torch.float32) - torch.as_tensor(dist, dtype=torch.float32))


def reward_terms(
    cfg,
    *,
    new_cell: Tensor,
    revisit: Tensor,
    bump: Tensor,
    step_count: Tensor,
    path_length: Tensor,
    p_battery: Tensor,
    p_battery_prev: Tensor,
    full_coverage: Tensor,
    at_base: Tensor,
    battery_empty: Tensor,
    guide_dist_prev: Optional[Tensor] = None,
    guide_dist: Optional[Tensor] = None,
    stranded: Optional[Tensor] = None,
    dock_home: Optional[Tensor] = None,
    home_deficit_prev: Optional[Tensor] = None,
    home_deficit: Optional[Tensor] = None,
) -> dict[str, Tensor]:
    """One step's reward for a batch of robots, and its parts (for logging).

    ``reward = w1 * r_coverage + w2 * r_energy + path_sign * w3 * r_path + r_penalty + r_terminal``,
    i.e. Eq 7 (via :func:`total_reward`) with the path term signed by ``cfg.path_sign``, plus the
    revisit / bump penalties and the optional terminal terms. Vectorized: no loop over the batch.

    Args:
        cfg: a :class:`permqn.common.config.RewardConfig`.
        new_cell: bool [B], the robot entered a never-visited cell this step (pays Eq 2).
        revisit: bool [B], the robot moved into an already-visited cell (pays ``-revisit_penalty``).
        bump: bool [B], the move hit an obstacle or the map edge (pays ``-bump_penalty``).
        step_count: [B], StepCount = actions taken so far INCLUDING this one.
        path_length: long [B], cumulative path length after this step.
        p_battery: [B], battery fraction after this step.
        p_battery_prev: [B], battery fraction before this step (used by ``energy_mode: delta``).
        full_coverage: bool [B], every coverable cell is now visited (pays ``coverage_bonus``).
        at_base: bool [B], the robot is at the base (with full coverage pays ``return_bonus``).
        battery_empty: bool [B], the battery is now empty (pays ``-empty_battery_penalty``).
        guide_dist_prev: [B], distance to the nearest target before the step (only read when
            ``cfg.guide_shaping > 0``; see :func:`guide_shaping_reward`).
        guide_dist: [B], the same after the step.
        stranded: bool [B], the robot was stranded this step (pays ``-stranded_penalty``; missions).
        dock_home: bool [B], the robot docked at the base this step (pays ``dock_bonus`` times the
            battery fraction used before the step; missions).
        home_deficit_prev, home_deficit: [B], :func:`permqn.world.missions.home_deficit` before and after
            the step (read when ``cfg.home_shaping > 0``: pays ``home_shaping * (prev - now)``, a
            potential-based term, ours).

    Returns:
        float32 tensors [B] under ``r_coverage`` (Eq 2, 0 unless ``new_cell``), ``r_energy`` (Eq 4
        or its change), ``r_path`` (Eq 3, unsigned), ``w1``, ``w2``, ``w3`` (Eqs 8-10 or the
        constant weights), ``r_penalty``, ``r_terminal`` and ``reward``.

    Raises:
        InputError: a mode field of ``cfg`` has an unknown value, or ``constant_weights`` is not 3 long.
    """
    check_config(cfg)
    dt = torch.float32
    p = p_battery.to(dt)
    s = step_count.to(dt)
    shape = torch.broadcast_shapes(
        *(t.shape for t in (new_cell, revisit, bump, s, path_length, p, p_battery_prev,
                            full_coverage, at_base, battery_empty))
    )
    zero = torch.zeros(shape, dtype=dt, device=p.device)
    r_coverage = _coverage_term(cfg, new_cell, s, zero)
    r_energy = _energy_term(cfg, p, p_battery_prev)
    r_path = _path_term(cfg, new_cell, revisit, path_length, s)
    w1, w2, w3 = _weights(cfg, p, zero)
    r_penalty = -cfg.revisit_penalty * revisit.to(dt) - cfg.bump_penalty * bump.to(dt)
    r_terminal = _terminal_term(cfg, full_coverage, at_base, battery_empty, p_battery_prev, stranded, dock_home)
    r_shaping = _shaping_term(cfg, zero, guide_dist_prev, guide_dist, home_deficit_prev, home_deficit)

    reward = total_reward(r_coverage, r_energy, cfg.path_sign * r_path, w1, w2, w3)
    reward = reward + r_penalty + r_terminal + r_shaping

    out = {
        "r_coverage": r_coverage,
        "r_energy": r_energy,
        "r_path": r_path,
        "w1": w1,
        "w2": w2,
        "w3": w3,
        "r_penalty": r_penalty,
        "r_terminal": r_terminal,
        "r_shaping": r_shaping,
        "reward": reward,
    }
    return {
        key: value if value.shape == shape and value.dtype == dt else (zero + value).to(dt)
        for key, value in out.items()
    }


def _coverage_term(cfg, new_cell: Tensor, s: Tensor, zero: Tensor) -> Tensor:
    """Eq 2 (or its periodic form), paid only on entering a never-visited cell."""
    coverage = coverage_reward if cfg.coverage_modulation == "literal" else periodic_coverage_reward
    return torch.where(new_cell, coverage(s, cfg.decay_factor, cfg.period), zero)


def _energy_term(cfg, p: Tensor, p_prev: Tensor) -> Tensor:
    """Eq 4, or its change (potential-based shaping: telescopes to Eq4(end) - Eq4(start))."""
    energy_args = (cfg.a1, cfg.b1, cfg.c2, cfg.energy_k, cfg.n)
    r_energy = energy_reward(p, *energy_args)
    if cfg.energy_mode == "delta":
        r_energy = r_energy - energy_reward(p_prev.to(torch.float32), *energy_args)
    return r_energy


def _path_term(cfg, new_cell: Tensor, revisit: Tensor, path_length: Tensor, s: Tensor) -> Tensor:
    """Eq 3, unsigned; in step mode PathLength is the length of the move just made (1 if the robot moved)."""
    if cfg.path_length_mode == "step":
        length = (new_cell | revisit).to(torch.float32)
    else:
        length = path_length.to(torch.float32)
    return path_length_reward(length, s, cfg.path_k)


def _weights(cfg, p: Tensor, zero: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(w1, w2, w3)``: Eqs 8-10 with ``energy_aware``, else the constant weights."""
    if cfg.energy_aware:
        return reward_weights(
            p, cfg.k1, cfg.k2, cfg.n, cfg.weight_gamma, cfg.weight_epsilon,
            cfg.eta1, cfg.eta2, cfg.eta3,
        )
    w1, w2, w3 = (zero + float(w) for w in cfg.constant_weights)
    return w1, w2, w3


def _terminal_term(cfg, full_coverage: Tensor, at_base: Tensor, battery_empty: Tensor, p_prev: Tensor,
                   stranded: Optional[Tensor], dock_home: Optional[Tensor]) -> Tensor:
    """The terminal terms (ours): coverage and return bonuses, the empty-battery penalty, and the
    missions' stranded penalty and dock bonus."""
    dt = torch.float32
    r_terminal = (
        cfg.coverage_bonus * full_coverage.to(dt)
        + cfg.return_bonus * (full_coverage & at_base).to(dt)
        - cfg.empty_battery_penalty * battery_empty.to(dt)
    )
    stranded_penalty = getattr(cfg, "stranded_penalty", 0.0)
    if stranded is not None and stranded_penalty > 0:
        r_terminal = r_terminal - stranded_penalty * stranded.to(dt)
    dock_bonus = getattr(cfg, "dock_bonus", 0.0)
    if dock_home is not None and dock_bonus > 0:
        r_terminal = r_terminal + dock_bonus * dock_home.to(dt) * (1.0 - p_prev.to(dt)).clamp(0, 1)
    return r_terminal


def _shaping_term(cfg, zero: Tensor, guide_dist_prev: Optional[Tensor], guide_dist: Optional[Tensor],
                  home_deficit_prev: Optional[Tensor], home_deficit: Optional[Tensor]) -> Tensor:
    """The potential-based shaping terms (ours): home shaping, then guide shaping."""
    dt = torch.float32
    r_shaping = zero
    home_shaping = getattr(cfg, "home_shaping", 0.0)
    if home_shaping > 0 and home_deficit_prev is not None and home_deficit is not None:
        r_shaping = r_shaping + home_shaping * (home_deficit_prev.to(dt) - home_deficit.to(dt))
    if cfg.guide_shaping > 0:
        if guide_dist_prev is None or guide_dist is None:
            raise ValueError("reward.guide_shaping > 0 needs guide_dist_prev and guide_dist")
        r_shaping = r_shaping + guide_shaping_reward(guide_dist_prev, guide_dist, cfg.guide_shaping).to(zero.device)
    return r_shaping
