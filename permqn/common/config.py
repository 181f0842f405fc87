"""Typed configuration: YAML files grouped by component, loaded into dataclasses.

A config file has one mapping per component (``env``, ``reward``, ``replay``, ``memory``,
``agent``, ``train``, ``logging``); each is loaded into the dataclass of that name below. Unknown
keys and values of the wrong type are errors (:class:`~permqn.common.errors.InputError`, naming the file
and the key). Command-line overrides are ``group.key=value`` with ``value`` parsed as YAML.

A config may start from another: ``base: dqn`` (a shipped config's name) or ``base: other.yaml`` (a
path, relative to the file that names it) takes every value of that config, and the file's own keys
override it key by key (groups are merged, a list or any other value replaces the base's). The base
may have a base of its own; a cycle is an error.

Every default here is ours: the paper's parameter tables are not in the text we implement. Each
default is documented in ``docs/configuration.md`` with its reason.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

from permqn.common.errors import InputError


# ----------------------------------------------------------------------------------------------
# Component groups
# ----------------------------------------------------------------------------------------------


@dataclass
class EnvConfig:
    """The world (docs/spec.md#world).

    Args:
        map: a map file (``.map``, ``.yaml``, ``.npy``, ``.png``) or ``random``.
        random_height: height of generated maps, an int or ``[lo, hi]`` (inclusive).
        random_width: width of generated maps, an int or ``[lo, hi]``.
        obstacle_density: obstacle density of generated maps, a float or ``[lo, hi]``.
        map_style: generated maps are ``iid`` (independent cells), ``rooms`` (floor plans: rooms,
            walls with doorways, the density as clutter inside the rooms;
            :func:`permqn.common.maps.room_map`) or ``mixed`` (half and half). Ours.
        batch_size: number of robots stepped together (0 = an unbatched env).
        start: base cell ``[row, col]``; ``None`` = seeded random cell of the largest free component.
        budget_factor: energy budget = ``budget_factor * n_free`` (used when ``energy_budget`` is None);
            a number, or ``[lo, hi]``: a factor drawn uniformly per episode from the env's seeded
            generator (ours, for training over a range of budgets; docs/missions.md).
        energy_budget: absolute energy budget, overrides ``budget_factor``.
        sensor_range: cells revealed ahead of the robot (the paper's is 1).
        return_to_base: the episode only terminates successfully back at the base.
        max_steps: truncation horizon; ``None`` = 2 x the energy budget.
        high_cost_density: fraction of free cells that are high-cost terrain (0 = off).
        high_cost: energy drained by entering a high-cost cell.
        dynamic_obstacles: number of randomly walking obstacles (0 = off).
        state_encoding: tabular ``state`` index: ``position`` (the paper's) or ``position_neighbours``.
        obs_crop: side of each square view of the observation.
        obs_scales: cell sizes of the robot-centred pooled views (1 = full resolution).
        obs_global: add a pooled view of the whole map.
        obs_guide: add the ``guide`` channel: the moves that start a shortest known path to the
            nearest unknown or unvisited cell (ours, off by default; docs/research/neural.md).
        cell_size: coarsen a map file to robot-sized cells: metres for a ROS ``.yaml`` map (read
            against its ``resolution``), else a whole number of pixels per side; a coarse cell is
            free only if all its pixels are (:func:`permqn.common.maps.coarsen`). ``None`` = as stored.
        memory_limit_gb: stop before allocating when the estimated memory of the map and batch
            exceeds this many GiB (:func:`permqn.common.maps.check_memory`); ``None`` = half the
            machine's memory (ours).
        dock: add action 4, dock (missions, docs/missions.md; off = the paper's four actions).
        recharge: maximum number of charges at the base (0 = off; implies dock and return_to_base).
        charge_steps: steps one charge lasts, the docking step included (>= 1).
        recharge_fraction: with ``recharge``, the share of episodes that run the recharge mission,
            in [0, 1]; the others run ``return_to_base`` with the dock (drawn per episode, seeded;
            ours, for training one model on both missions; 1 = every episode, no draw).
        obs_home: add the ``home_distance`` channel (shortest known path home / battery capacity).
        obs_home_guide: add the ``home_guide`` channel (the moves that start a shortest known path
            home) and the ``home_spare`` plane (energy left beyond the path home and a margin, in
            units of ``home_spare_steps`` steps, clipped to [0, 1]); ours, for the
            mission-trained DQN (docs/missions.md).
        home_spare_steps: steps of spare energy that fill the ``home_spare`` plane (default
            ``permqn.world.missions.HOME_SPARE_SCALE`` = 64); fewer make the point where the plane reaches
            0 easier to read (16 resolves a step in 16 of the plane's 255 levels; ours, for the
            guided mission model, docs/missions.md).
        obs_home_closer: with ``obs_home_guide``, add the ``home_closer`` plane (255 when the last
            move brought the robot one step closer to home along its known path): a one-step memory
            of having turned home (ours, docs/missions.md).
    """

    map: str = "random"
    random_height: Union[int, list[int]] = 16
    random_width: Union[int, list[int]] = 16
    obstacle_density: Union[float, list[float]] = 0.2
    map_style: Literal["iid", "rooms", "mixed"] = "iid"
    batch_size: int = 0
    start: Optional[list[int]] = None
    budget_factor: Union[float, list[float]] = 3.0
    energy_budget: Optional[float] = None
    sensor_range: int = 1
    return_to_base: bool = False
    max_steps: Optional[int] = None
    high_cost_density: float = 0.0
    high_cost: float = 3.0
    dynamic_obstacles: int = 0
    state_encoding: Literal["position", "position_neighbours"] = "position"
    obs_crop: int = 11
    obs_scales: list[int] = field(default_factory=lambda: [1, 3, 9])
    obs_global: bool = True
    obs_guide: bool = False
    cell_size: Optional[float] = None
    memory_limit_gb: Optional[float] = None
    dock: bool = False
    recharge: int = 0
    charge_steps: int = 1
    recharge_fraction: float = 1.0
    obs_home: bool = False
    obs_home_guide: bool = False
    home_spare_steps: float = 64.0
    obs_home_closer: bool = False


@dataclass
class RewardConfig:
    """How the environment assembles the paper's reward (docs/spec.md#rewards, ``docs/research/reward.md``).

    Used by :func:`permqn.paper.rewards.reward_terms`. Every default is ours (the paper's Tables 1-2 are
    not in the text); ``docs/research/reward.md`` gives the reason for each.

    Args:
        coverage_modulation: Eq 2 ``literal`` (sin(pi*s) = 0 for integer s, so it is pure decay) or
            ``periodic`` (our form, ``decay**s * (1 + 0.5 sin(2 pi s / T))``: T really is the period).
        decay_factor: Eq 2 DecayFactor.
        period: Eq 2 T (only a divisor in the literal form).
        path_length_mode: Eq 3 PathLength is the ``step`` just made (1 if the robot moved, else 0) or
            the ``cumulative`` length.
        path_sign: sign (and scale) with which the path term enters Eq 7; negative = a cost.
        path_k: Eq 3 K.
        energy_mode: ``literal`` pays Eq 4 every step; ``delta`` pays its change (potential-based).
        a1: Eq 5. b1: Eq 5. c2: Eq 6. energy_k: Eq 6 k. n: battery threshold of Eqs 4, 6, 8.
        energy_aware: use the battery-dependent weights of Eqs 8-10; off = ``constant_weights``.
        k1: Eq 8. k2: Eq 9. weight_gamma: Eq 10 gamma. weight_epsilon: Eq 10 epsilon.
        eta1: Eq 8. eta2: Eq 9. eta3: Eq 10 (offsets inside the denominators, as printed).
        constant_weights: ``[w1, w2, w3]`` when ``energy_aware`` is off (the default is close to the
            Eqs 8-10 weights at a full battery: about 1.0, 0.073, 0.095).
        revisit_penalty: paid (as a negative reward) on moving into an already-visited cell.
        bump_penalty: paid on a bump.
        guide_shaping: scale of the distance-to-nearest-target shaping (ours, not in the paper;
            :func:`permqn.paper.rewards.guide_shaping_reward`); 0 = off.
        coverage_bonus: terminal bonus on full coverage (extension, 0 = off).
        return_bonus: terminal bonus for ending at the base (extension, 0 = off).
        empty_battery_penalty: terminal penalty for running the battery empty (extension, 0 = off).
        stranded_penalty: missions: paid (as a negative reward) on the step a robot is stranded
            (ours, 0 = off).
        dock_bonus: missions: paid on a dock at the base (a charge or an episode-ending dock),
            times the fraction of the battery used before it, so docking with a full battery pays
            nothing (ours, 0 = off).
        home_shaping: missions: potential-based shaping on the energy deficit of the way home,
            ``home_shaping * (deficit_prev - deficit)`` with ``deficit = max(0, d + margin - E)``
            (``d`` the known path home, ``E`` the energy, ``permqn.world.missions.HOME_MARGIN``); ours, 0 = off.
    """

    coverage_modulation: Literal["literal", "periodic"] = "literal"
    decay_factor: float = 0.999
    period: float = 50.0
    path_length_mode: Literal["step", "cumulative"] = "step"
    path_sign: float = -1.0
    path_k: float = 100.0
    energy_mode: Literal["literal", "delta"] = "literal"
    a1: float = 0.5
    b1: float = 0.1
    c2: float = 1.0
    energy_k: float = 10.0
    n: float = 0.3
    energy_aware: bool = True
    k1: float = 10.0
    k2: float = 0.1
    weight_gamma: float = 0.1
    weight_epsilon: float = 0.05
    eta1: float = 0.0
    eta2: float = 0.0
    eta3: float = 0.0
    constant_weights: list[float] = field(default_factory=lambda: [1.0, 0.1, 0.1])
    revisit_penalty: float = 0.1
    bump_penalty: float = 0.3
    guide_shaping: float = 0.0
    coverage_bonus: float = 0.0
    return_bonus: float = 0.0
    empty_battery_penalty: float = 0.0
    stranded_penalty: float = 0.0
    dock_bonus: float = 0.0
    home_shaping: float = 0.0


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _is_sequence_type(tp: Any) -> bool:
    return tp in (list, tuple) or typing.get_origin(tp) in (list, tuple)


def _coerce(value: Any, tp: Any, where: str, source: str, at: str = "") -> Any:
    """Check (and lightly coerce) ``value`` against the annotation ``tp``.

    Lists and tuples are checked element by element (``list[float]``, ``tuple[int, ...]``, a
    fixed-length ``tuple[int, float]``, nested and inside ``Optional``/``Union``); a bad element is
    named by its index: ``KEY: entry [i][j]: PROBLEM``. Both come back as lists (YAML has no
    tuples), and an element keeps the value YAML gave it: an integer in a list of numbers stays an
    integer, so a config reads back as written.

    Args:
        value: the value read from YAML or an override.
        tp: the field's annotation.
        where: the dotted key, for error messages.
        source: the file, for error messages.
        at: the index path of ``value`` inside the key's value (``"[1][0]"``), ``""`` at the top.
    """
    def fail(problem: str) -> InputError:
        return InputError(source, f"{where}: {f'entry {at}: ' if at else ''}{problem}")

    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        options = [arg for arg in args if arg is not type(None)]
        sequences = [arg for arg in options if _is_sequence_type(arg)]
        if isinstance(value, (list, tuple)) and len(sequences) == 1:
            # a list against the one list type: its own error, which names the bad element
            return _coerce(value, sequences[0], where, source, at)
        errors = []
        for arg in options:
            try:
                return _coerce(value, arg, where, source, at)
            except InputError as err:
                errors.append(err.problem.removeprefix(f"{where}: ").removeprefix(f"entry {at}: "))
        raise fail(f"{value!r} is not a valid value ({'; '.join(errors)})")
    if origin is Literal:
        if value not in args:
            raise fail(f"{value!r} is not one of {list(args)}")
        return value
    if _is_sequence_type(tp):
        if not isinstance(value, (list, tuple)):
            raise fail(f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:  # fixed length, a type per entry
            if len(value) != len(args):
                raise fail(f"expected a list of {len(args)} entries, got {value!r}")
            element_types = args
        else:
            element_types = (args[0] if args else Any,) * len(value)
        out = []
        for i, (v, element_tp) in enumerate(zip(value, element_types)):
            checked = _coerce(v, element_tp, where, source, f"{at}[{i}]")
            out.append(v if isinstance(checked, float) else checked)  # checked, kept as written
        return out
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, source, prefix=where)
    if tp is bool:
        if not isinstance(value, bool):
            raise fail(f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail(f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail(f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise fail(f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise fail(f"expected a string, got {value!r}")
        return value
    raise fail(f"unsupported type {_type_name(tp)}")


def from_dict(cls: type, data: Any, source: str = "<config>", prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types.

    Args:
        cls: the dataclass type.
        data: a mapping (``None`` = all defaults).
        source: the file name used in error messages.
        prefix: dotted path of ``data`` inside the file, for error messages.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(source, f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise InputError(
            source, f"unknown key {where}{unknown[0]}: (known keys: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for key, value in data.items():
        where = f"{prefix}.{key}" if prefix else key
        kwargs[key] = _coerce(value, hints[key], where, source)
    return cls(**kwargs)


def to_dict(obj: Any) -> dict:
    """A plain-dict (YAML/JSON-serialisable) copy of a config dataclass."""
    return dataclasses.asdict(obj)


def _read_mapping(path: Path) -> dict:
    """One YAML file as a mapping (no ``base`` resolved), raising :class:`InputError` naming the file."""
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read config: {err}") from None
    except yaml.YAMLError as err:
        raise InputError(path, f"invalid YAML: {str(err).splitlines()[0]}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(path, "config must be a mapping of component groups")
    return data


def merge(base: dict, variant: dict) -> dict:
    """``variant`` over ``base``, key by key: two mappings under one key are merged the same way;
    any other value of ``variant`` (a list, a number, ``null``) replaces the base's. A new dict."""
    out = dict(base)
    for key, value in variant.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def base_path(value: Any, source: str | Path) -> Path:
    """The file a ``base:`` value of the config ``source`` names: a shipped config's name (``dqn``)
    or a path, relative to the directory of ``source`` unless absolute."""
    from permqn.common import names

    if not isinstance(value, str) or not value.strip():
        raise InputError(source, f"base: must be a shipped config's name or a path to a YAML file, got {value!r}")
    value = value.strip()
    if "/" in value or "\\" in value or Path(value).suffix:
        path = Path(value).expanduser()
        path = path if path.is_absolute() else Path(source).parent / path
        if not path.is_file():
            raise InputError(source, f"base: {value!r}: no such config file ({path})")
        return path
    path = names.config_dir() / f"{value}.yaml"
    if not path.is_file():
        raise InputError(source, f"base: no shipped config named {value!r} (shipped: "
                                 f"{', '.join(names.config_names())}; or give a path to a YAML file)")
    return path


def resolve_base(data: dict, source: str | Path, _chain: tuple = ()) -> dict:
    """``data`` (read from ``source``) over its ``base:`` chain: the whole config it stands for,
    without the ``base`` key (see :func:`merge`).

    Raises:
        InputError: naming ``source`` when a ``base`` is not a known config or file, or when the
            chain comes back to a file already in it.
    """
    if "base" not in data:
        return data
    data = dict(data)
    parent = base_path(data.pop("base"), source)
    here = Path(source).resolve()
    chain = (*_chain, here)
    if parent.resolve() in chain:
        loop = " -> ".join(p.name for p in (*chain, parent.resolve()))
        raise InputError(source, f"base: the chain of bases is a cycle ({loop})")
    return merge(resolve_base(_read_mapping(parent), parent, chain), data)


def read_yaml(path: str | Path) -> dict:
    """Read a config mapping, with its ``base:`` chain resolved (:func:`resolve_base`), raising
    :class:`InputError` naming the file on any problem."""
    path = Path(path)
    return resolve_base(_read_mapping(path), path)


def apply_overrides(data: dict, overrides: list[str], source: str = "command line") -> dict:
    """Apply ``group.key=value`` overrides (value parsed as YAML) to a nested dict, in place."""
    for item in overrides:
        if "=" not in item:
            raise InputError(source, f"override {item!r} is not of the form group.key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        parts = key.split(".")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(source, f"override {item!r}: {part} is not a group")
        node[parts[-1]] = value
    return data


# ----------------------------------------------------------------------------------------------
# Agents, replay, memory, training, logging
# ----------------------------------------------------------------------------------------------


@dataclass
class ReplayConfig:
    """Prioritized replay (docs/spec.md#replay). Shared by both modes; tabular-only and neural-only
    fields say so.

    Args:
        enabled: replay on/off (off = plain online Q-learning).
        capacity: buffer size.
        n_step: N of Eq 12 (rewards in the multi-step window).
        gamma: discount of Eq 12.
        time_decay: TimeDecayFactor of Eq 11.
        epsilon: epsilon of Eq 11 (also the floor negative priorities are clipped to).
        batch_size: transitions replayed per update.
        update_weight: tabular Eq 14 ``probability`` (literal P_i) or ``normalized`` (P_i * size).
        replay_every: tabular: replay a batch every this many env steps.
        sampler: neural: ``perm`` (the paper's priority), ``td`` (torchrl PrioritizedSampler) or ``uniform``.
        td_error_mix: neural: add this times |TD error| to the paper's priority (0 = off).
        importance_weights: neural: correct the sampling bias with importance weights.
    """

    enabled: bool = True
    capacity: int = 10000
    n_step: int = 5
    gamma: float = 0.9
    time_decay: float = 0.999
    epsilon: float = 0.01
    batch_size: int = 32
    update_weight: Literal["probability", "normalized"] = "probability"
    replay_every: int = 1
    sampler: Literal["perm", "td", "uniform"] = "perm"
    td_error_mix: float = 0.0
    importance_weights: bool = False


@dataclass
class MemoryConfig:
    """Trajectory memory and stagnation-triggered recall (docs/spec.md#memory).

    Args:
        enabled: memory on/off.
        capacity: M, trajectories kept.
        mu: ``[mu1, mu2, mu3]`` of Eq 16 (must sum to 1).
        retrieve_k: trajectories retrieved by Eq 15 distance.
        window: stagnation when no new cell for this many steps.
        repeat_limit: stagnation when one transition repeats more than this within the window.
        replace: full-capacity rule: ``lowest`` (docs/spec.md#memory: the lowest-weight trajectory is
            replaced, the fidelity default) or ``lighter`` (ours: only by a heavier one, as
            Algorithm 2 does for the replay buffer; the memory then keeps its best trajectories).
    """

    enabled: bool = True
    capacity: int = 20
    mu: list[float] = field(default_factory=lambda: [0.5, 0.3, 0.2])
    retrieve_k: int = 3
    window: int = 10
    repeat_limit: int = 3
    replace: Literal["lowest", "lighter"] = "lowest"


@dataclass
class TabularConfig:
    """Exact tabular PERM-QN (Algorithm 1), ``permqn.learners.tabular``; every default is ours.

    The training map is fixed for a tabular run (a Q-table indexes cells of one map): a map file,
    or with ``env.map: random`` one map drawn from the generator with the run seed. The base is
    ``env.start``, else one seeded cell of the largest free component, fixed for the whole run.

    Args:
        state: the Q-table's state. ``position`` (the paper's: the cell index);
            ``position_neighbours`` (cell x 4 bits "neighbour visited or known obstacle", the env's
            encoding); ``position_coverage`` (cell x cells covered so far, ours); and
            ``position_neighbours_coverage`` (both, ours); ``frontier_neighbours`` (ours,
            map-independent, computed from ``known_map``: with a target — a cell neither visited
            nor a known obstacle — next to the robot, 4 bits "neighbour is a target"; else 4 bits
            "this move starts a shortest known path to the nearest target" and that path's length
            clipped at 4; both x 4 bits "neighbour is a known obstacle"; 1,280 states). The
            coverage count is read off the step's ``n_visited`` key.
        battery_bins: also split the state by battery level into this many equal bins (0 = off,
            ours; used by the energy study so that the policy can react to the battery).
        frontier_dist: ``frontier_neighbours`` keeps known path lengths 1 .. ``frontier_dist - 1``
            to the nearest target apart; longer ones share one value (ours).
        robots: robots stepped together, sharing the one Q-table, replay buffer and memory (an
            extension for throughput; 1 = Algorithm 1 exactly). Training runs in rounds of one
            episode per robot.
        alpha: learning rate of Eqs 1 and 14.
        gamma: discount of Eqs 1 and 14 (``replay.gamma`` is Eq 12's, for priorities only).
        epsilon_start: initial epsilon of epsilon-greedy.
        epsilon_end: final epsilon.
        epsilon_decay: multiplicative decay of epsilon per round (per episode with one robot).
        q_init: initial Q value (optimistic values explore untried actions).
        recall_match: Algorithm 3 matching, ``first`` (literal) or ``first_viable``
            (see :func:`permqn.paper.memory.recall_actions`).
        eval_stuck: in-training greedy evaluations stop after this many steps without a new cell
            (0 = the number of free cells); the final ``metrics.json`` evaluation never does.
        distance_shaping: ours, ``frontier_neighbours`` only: add the potential-based shaping term
            ``c * (d - gamma * d')`` (Ng et al. 1999; potential ``-c * d``, ``d`` = known path length
            to the nearest target) to the reward the Q-table learns from. It leaves the optimal
            policy unchanged and rewards each step of a long backtrack at once (0 = off).
        loop_guard: ours: the greedy action (in training and in evaluation) is, among the allowed
            actions whose Q is within this margin of the best, the one taken least often from the
            robot's cell so far in the episode (:func:`permqn.learners.tabular.guarded_greedy`);
            it breaks the cycles of a deterministic greedy policy over an aliased state.
            Negative = off (plain greedy); 0 = only exact ties rotate.
    """

    state: Literal["position", "position_neighbours", "position_coverage",
                   "position_neighbours_coverage", "frontier_neighbours"] = "frontier_neighbours"
    battery_bins: int = 0
    frontier_dist: int = 4
    robots: int = 16
    alpha: float = 0.1
    gamma: float = 0.98
    epsilon_start: float = 0.3
    epsilon_end: float = 0.0
    epsilon_decay: float = 0.7
    q_init: float = 0.0
    recall_match: Literal["first", "first_viable"] = "first"
    eval_stuck: int = 0
    distance_shaping: float = 0.0
    loop_guard: float = -1.0


@dataclass
class DQNConfig:
    """Neural PERM-QN: CNN Q-network trained with torchrl's DQNLoss.

    Args:
        channels: conv channels per layer.
        hidden: MLP hidden width.
        lr: Adam learning rate.
        gamma: discount.
        double_dqn: use double DQN targets.
        loss: ``l2`` or ``smooth_l1``.
        target_update: ``soft`` (tau) or ``hard`` (every ``target_update_interval`` updates).
        tau: soft-update rate.
        target_update_interval: hard-update period in updates.
        grad_clip: gradient-norm clip.
        eps_start: initial exploration epsilon.
        eps_end: final epsilon.
        eps_frames: frames over which epsilon anneals.
        frames_per_batch: frames collected per collector batch (all envs together).
        updates_per_batch: gradient updates per collected batch.
        warmup_frames: frames collected before learning starts.
        eval_random: held-out generated maps of the periodic (and, without ``train.eval_maps``,
            the final) greedy evaluation: a list of ``[H, W, density, count]``; their seeds are
            disjoint from the training env's.
        eval_epsilon: loop breaker of the evaluated greedy policy: while the robot stagnates
            (``memory.window`` / ``memory.repeat_limit``), a random action with this probability
            (0 = pure greedy). Part of the policy, stored with the checkpoint and used by eval.py.
        eval_breaker: what the loop breaker does: ``random`` (a random move, not into a known
            obstacle when masking is on) or ``guide`` (a move of the ``guide`` channel: towards the
            nearest unknown/unvisited cell; needs ``env.obs_guide``). Ours; docs/research/neural.md.
        threads: torch CPU threads (0 = torch's default).
        mask_known_obstacles: ours: the Q-values of moves into a cell the robot knows is an
            obstacle (or off the map) are pushed far down inside the network and exploration never
            picks them, so neither the greedy policy nor the bootstrap wastes steps on known bumps.
        replay_ratio: gradient updates per collected env frame (ours); fractions carry over from
            batch to batch. 0 = ``updates_per_batch`` updates per batch (the first default: 4 per
            256 frames = 1/64). Replayed transitions per frame = ``replay_ratio x replay.batch_size``.
        n_step: n of the n-step TD target (:func:`permqn.learners.dqn.n_step_transitions` on each collected batch; the
            target is the discounted n-step reward plus ``gamma**n`` times the value n steps later,
            cut at the episode's end and at the batch's end). 1 = one-step TD (the first default).
        fused_forward: compute the online network's values of the observation and of the next
            observation (double DQN's argmax) in one forward over both
            (:class:`permqn.learners.dqn.FusedDQNLoss`) instead of torchrl's two. Same loss; which is
            faster depends on the device (``bench/train_throughput.py``).
        dueling: dueling Q head (value + advantage streams, Wang et al. 2016) instead of one MLP.
        eval_missions: missions of the periodic held-out evaluation (ours): a list of
            ``[budget_factor, recharge]``, each a ``return_to_base`` mission (``recharge`` 0) or a
            recharge mission with at most ``recharge`` charges; every entry runs the held-out maps and
            the selection score (``train.keep_best``) is over all of them. Empty = one evaluation
            with the env's own settings (the first default).
        init_from: a ``kind: dqn`` checkpoint (a path, or a shipped model's name such as ``cnn-dqn``)
            whose weights start a new run (ours): layers of equal
            shape are copied, the first conv by observation channel name (new channels start at 0),
            the last layer by action (a new action keeps its fresh weights). ``None`` = random.
        ignore_channels: observation channels the network does not read (their input is zeroed;
            ours). The mission model ignores ``step_fraction``: steps / max_steps means something
            else in every mission (``max_steps`` grows with the charges), so a network that reads it
            would behave differently with ``recharge`` than in its ``return_to_base`` training.
        guide_actions: the network chooses only among the moves of the ``guide`` channel (the
            moves that start a shortest known path to the nearest target, frontier's candidates):
            the other moves' values are pushed down by ``MASK_PENALTY`` inside the network and
            exploration never picks them (when no guide move is left, nothing is masked by it).
            The planner proposes, the network picks; since every guide move shortens the way to a
            target, no loop breaker is needed for coverage. Ours; needs ``env.obs_guide``.
            With ``env.obs_home_guide`` (a mission model) the moves of a shortest known path home
            are allowed too, so the network decides when to turn home.
        lr_end: the learning rate falls linearly from ``lr`` at frame 0 to this at
            ``train.total_frames`` (``None``: constant ``lr``). Ours: with a constant rate
            the held-out quality of a long run drifts once epsilon is at its floor.
    """

    channels: list[int] = field(default_factory=lambda: [32, 64, 64])
    hidden: int = 256
    lr: float = 5e-4
    gamma: float = 0.97
    double_dqn: bool = True
    loss: Literal["l2", "smooth_l1"] = "smooth_l1"
    target_update: Literal["soft", "hard"] = "soft"
    tau: float = 0.01
    target_update_interval: int = 500
    grad_clip: float = 10.0
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_frames: int = 100000
    frames_per_batch: int = 512
    updates_per_batch: int = 4
    warmup_frames: int = 2000
    eval_random: list[tuple[int, int, float, int]] = field(default_factory=lambda: [[24, 24, 0.1, 2], [40, 40, 0.2, 2]])
    eval_epsilon: float = 0.0
    eval_breaker: Literal["random", "guide"] = "random"
    threads: int = 0
    mask_known_obstacles: bool = False
    replay_ratio: float = 0.0
    n_step: int = 1
    fused_forward: bool = False
    dueling: bool = False
    eval_missions: list[tuple[float, int]] = field(default_factory=list)
    init_from: Optional[str] = None
    ignore_channels: list[str] = field(default_factory=list)
    guide_actions: bool = False
    lr_end: Optional[float] = None


@dataclass
class TeamConfig:
    """The learned team explorer (``mode: team``; :mod:`permqn.learners.team_window`,
    docs/teams.md#the-learned-team): evolution strategies on whole team episodes of generated maps
    (``env``'s random maps), minimising the mean makespan ratio.

    Args:
        robots: team sizes trained on, one per generation in turn (a generation's pairs all run
            the same maps with the same K).
        teams: teams (generated maps, fresh each generation) per generation.
        generations: ES generations.
        population: antithetic pairs per generation.
        sigma: perturbation scale (of the window scorer's weights, and of the logarithms of the
            team weights: 0.3 changes a team weight by about a third).
        lr: Adam step size, in the same units.
        init_from: the ``kind: window`` model whose first block starts the local scorer (a shipped
            model's name or a checkpoint file).
        random_samples: team weight vectors drawn log-uniformly from
            ``team_window.PARAM_BOX`` and scored on one set of training maps before ES; ES starts
            from the best of them and the start weights (0 = ES from the start weights).
        learn_window: also fit the window scorer's weights (else only the team weights).
        holdout_teams: fixed held-out generated maps per team size (another seed), scored every
            ``eval_every`` generations and used for ``metrics.json``.
        eval_every: generations between held-out scores (and ``checkpoint.pt`` writes).
        units: the units of the team weights (``team_window.UNITS``): ``cells``, or ``share``
            (lengths in units of one robot's share of the map, so that weights fitted on small maps
            carry over to large maps and large teams).
        grow_maps: the generated maps of team size K have ``env``'s sides times ``sqrt(K / 4)``
            (every robot's share of a map about the same at every K, as a larger team is sent to a
            larger map); off: the same maps for every K.
        extend: a team model (a shipped model's name or a ``kind: team-window`` checkpoint) that
            this run's weights extend: ``checkpoint.pt`` holds its weights for teams smaller than
            ``extend_from`` and this run's for teams of ``extend_from`` robots or more (one policy
            for every K, with weights of its own for large teams). The search starts from the
            weights the extended model gives a team of ``extend_from`` robots, read in this run's
            ``units`` (the random search, if any, keeps them unless a sample beats them); null:
            the run's weights alone, started from ``START_PARAMS``.
        extend_from: the smallest team size that uses this run's weights when ``extend`` is set
            (0: the smallest of ``robots``).
    """

    robots: list[int] = field(default_factory=lambda: [2, 4, 8])
    teams: int = 48
    generations: int = 24
    population: int = 8
    sigma: float = 0.3
    lr: float = 0.1
    init_from: str = "window-es"
    random_samples: int = 48
    learn_window: bool = False
    holdout_teams: int = 32
    eval_every: int = 5
    units: Literal["cells", "share"] = "cells"
    grow_maps: bool = False
    extend: Optional[str] = None
    extend_from: int = 0


@dataclass
class TrainConfig:
    """The training run.

    Args:
        episodes: tabular: training episodes.
        total_frames: neural: env frames collected in total.
        eval_every: evaluate greedily every this many episodes (tabular) or frames (neural).
        eval_episodes: episodes per greedy evaluation.
        eval_maps: map files for the final evaluation (``metrics.json``); empty = the training map
            (tabular) or held-out generated maps (neural).
        checkpoint_every: write ``checkpoint.pt`` every this many episodes/frames (0 = only at the end).
        stop_at: stop after this many episodes/frames even if more are configured (for tests and
            resume checks; 0 = off).
        keep_best: neural: also write ``best.pt``, the weights of the periodic evaluation (held-out
            generated maps) with the highest ``coverage - 0.05 * steps_ratio``, and ``best.json``,
            that evaluation (ours: DQN's greedy quality is not monotone in training time).
    """

    episodes: int = 64
    total_frames: int = 200000
    eval_every: int = 50
    eval_episodes: int = 3
    eval_maps: list[str] = field(default_factory=list)
    checkpoint_every: int = 0
    stop_at: int = 0
    keep_best: bool = False


@dataclass
class CollectorConfig:
    """Where the training env steps run (``permqn.envs.collectors``; docs/research/scaling.md).

    Args:
        backend: ``direct`` (torchrl's ``Collector`` in the learner's process), ``multi`` (torchrl's
            multi-process collector on this machine) or ``ray`` (torchrl's ``RayCollector``: on this
            machine, or on the Ray cluster of ``RAY_ADDRESS``; needs ``pip install 'permqn[ray]'``).
        workers: collector workers for ``multi`` / ``ray``, each stepping its own env of
            ``env.batch_size`` robots (``direct`` runs exactly one).
        worker_cpus: ``ray``: CPUs reserved per worker actor.
    """

    backend: Literal["direct", "multi", "ray"] = "direct"
    workers: int = 1
    worker_cpus: float = 1.0


@dataclass
class LoggingConfig:
    """TensorBoard and console output.

    Args:
        tensorboard: write TensorBoard events.
        image_every: log a coverage-map image every this many episodes (tabular) / evals (neural).
        progress: show a progress bar.
    """

    tensorboard: bool = True
    image_every: int = 50
    progress: bool = True


@dataclass
class Config:
    """A whole run: one group per component.

    Args:
        name: run name prefix (run dirs are ``runs/{name}__{seed}__{time}``).
        seed: the one seed of the run.
        device: ``cpu`` or ``cuda``.
        mode: ``tabular`` (exact PERM-QN), ``dqn`` (neural) or ``team`` (the learned team
            explorer, :class:`TeamConfig`).
    """

    name: str = "default"
    seed: int = 0
    device: str = "cpu"
    mode: Literal["tabular", "dqn", "team"] = "tabular"
    env: EnvConfig = field(default_factory=EnvConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    tabular: TabularConfig = field(default_factory=TabularConfig)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    team: TeamConfig = field(default_factory=TeamConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)


# ----------------------------------------------------------------------------------------------
# Ranges: every field's allowed values, checked when a config is loaded
# ----------------------------------------------------------------------------------------------
# A rule returns ``None`` for a good value, else the problem in words. Types are checked before
# (``_coerce``, which also rejects NaN and infinities); these are the ranges. Every field has a
# rule, ``ANY`` where every value of the type is allowed (tests/test_config.py walks them all).


def ANY(v):  # noqa: N802 - a rule name, like the others
    return None


def at_least(lo):
    return lambda v: None if v >= lo else f"must be >= {lo}, got {v!r}"


def above(lo):
    return lambda v: None if v > lo else f"must be > {lo}, got {v!r}"


def within(lo, hi, lo_open=False, hi_open=False):
    def rule(v):
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        return None if ok else f"must lie in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}, got {v!r}"
    return rule


def optional(rule):
    return lambda v: None if v is None else rule(v)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def int_or_range(lo):
    """An int >= lo or an inclusive ``[a, b]`` pair of ints with lo <= a <= b."""
    def rule(v):
        pair = v if isinstance(v, list) else [v, v]
        if len(pair) != 2 or not all(_is_int(x) for x in pair):
            return f"must be an integer or a [lo, hi] pair of integers, got {v!r}"
        return None if lo <= pair[0] <= pair[1] else f"must be >= {lo} (and lo <= hi), got {v!r}"
    return rule


def positive_or_range(v):
    """A number > 0 or an inclusive ``[lo, hi]`` pair of numbers with 0 < lo <= hi."""
    pair = v if isinstance(v, list) else [v, v]
    if len(pair) != 2 or not all(_is_num(x) for x in pair):
        return f"must be a number or a [lo, hi] pair of numbers, got {v!r}"
    return None if 0 < pair[0] <= pair[1] else f"must be > 0 (and lo <= hi), got {v!r}"


def eval_missions_list(v):
    for item in v:
        ok = isinstance(item, list) and len(item) == 2 and _is_num(item[0]) and _is_int(item[1])
        if not ok or not item[0] > 0 or item[1] < 0:
            return f"must be a list of [budget_factor > 0, recharge >= 0], got {item!r}"
    return None


def channel_name_list(v):
    return None if all(isinstance(x, str) and x.strip() for x in v) else f"must be a list of channel names, got {v!r}"


def checkpoint_path(v):
    """A ``.pt`` checkpoint file or a shipped model's name (:func:`permqn.common.names.model_path`)."""
    from permqn.common import names

    if v.strip().endswith(".pt") or v.strip() in names.model_names():
        return None
    return f"must be a shipped model's name ({', '.join(names.model_names())}) or a .pt checkpoint file, got {v!r}"


def density_or_range(v):
    pair = v if isinstance(v, list) else [v, v]
    if len(pair) != 2 or not all(_is_num(x) for x in pair):
        return f"must be a number or a [lo, hi] pair of numbers, got {v!r}"
    return None if 0 <= pair[0] <= pair[1] < 1 else f"must lie in [0, 1) (and lo <= hi), got {v!r}"


def numbers(count=None, lo=None, positive_int=False, min_len=0):
    """A list of numbers (``count`` of them, each >= lo; whole numbers with ``positive_int``)."""
    def rule(v):
        if count is not None and len(v) != count:
            return f"must be a list of {count} numbers, got {v!r}"
        if len(v) < min_len:
            return f"must have at least {min_len} entries, got {v!r}"
        if positive_int and not all(_is_int(x) and x >= 1 for x in v):
            return f"must be a list of integers >= 1, got {v!r}"
        if not all(_is_num(x) for x in v):
            return f"must be a list of numbers, got {v!r}"
        if lo is not None and not all(x >= lo for x in v):
            return f"entries must be >= {lo}, got {v!r}"
        return None
    return rule


def cell(v):
    if len(v) != 2 or not all(_is_int(x) and x >= 0 for x in v):
        return f"must be [row, col], two integers >= 0, got {v!r}"
    return None


def map_source(v):
    return None if v.strip() else "must be a map file or 'random', got ''"


def device_name(v):
    return None if re.fullmatch(r"cpu|cuda(:\d+)?", v) else f"must be 'cpu', 'cuda' or 'cuda:N', got {v!r}"


def run_name(v):
    ok = bool(v) and not re.search(r"[/\\\s]", v) and v not in (".", "..")
    return None if ok else f"must be a non-empty name without slashes or spaces, got {v!r}"


def eval_maps_list(v):
    return None if all(isinstance(x, str) and x.strip() for x in v) else f"must be a list of map files, got {v!r}"


def eval_random_list(v):
    for item in v:
        ok = (isinstance(item, list) and len(item) == 4 and _is_int(item[0]) and _is_int(item[1])
              and _is_num(item[2]) and _is_int(item[3]))
        if not ok or item[0] < 2 or item[1] < 2 or not 0 <= item[2] < 1 or item[3] < 1:
            return f"must be a list of [H >= 2, W >= 2, density in [0, 1), count >= 1], got {item!r}"
    return None


def odd_at_least_3(v):
    return None if v >= 3 and v % 2 == 1 else f"must be an odd number >= 3, got {v!r}"


UNIT = within(0.0, 1.0)
RATE = within(0.0, 1.0, lo_open=True)  # (0, 1]: a decay or learning rate of 0 would do nothing

#: ``{"group.key": rule}`` for every field (top-level fields without a group).
RULES: dict = {
    "name": run_name, "seed": within(0, 2**63 - 1), "device": device_name, "mode": ANY,
    # env
    "env.map": map_source, "env.random_height": int_or_range(2), "env.random_width": int_or_range(2),
    "env.obstacle_density": density_or_range, "env.map_style": ANY, "env.batch_size": at_least(0), "env.start": optional(cell),
    "env.budget_factor": positive_or_range, "env.energy_budget": optional(above(0)), "env.sensor_range": at_least(1),
    "env.return_to_base": ANY, "env.max_steps": optional(at_least(1)),
    "env.high_cost_density": within(0.0, 1.0, hi_open=True), "env.high_cost": above(0),
    "env.dynamic_obstacles": at_least(0), "env.state_encoding": ANY, "env.obs_crop": odd_at_least_3,
    "env.obs_scales": numbers(positive_int=True, min_len=1), "env.obs_global": ANY, "env.obs_guide": ANY,
    "env.cell_size": optional(above(0)), "env.memory_limit_gb": optional(above(0)),
    "env.dock": ANY, "env.recharge": at_least(0), "env.charge_steps": at_least(1), "env.obs_home": ANY,
    "env.obs_home_guide": ANY, "env.recharge_fraction": UNIT, "env.home_spare_steps": above(0),
    "env.obs_home_closer": ANY,
    # reward
    "reward.coverage_modulation": ANY, "reward.decay_factor": RATE, "reward.period": above(0),
    "reward.path_length_mode": ANY, "reward.path_sign": ANY, "reward.path_k": above(0),
    "reward.energy_mode": ANY, "reward.a1": at_least(0), "reward.b1": at_least(0), "reward.c2": at_least(0),
    "reward.energy_k": above(0), "reward.n": within(0.0, 1.0, lo_open=True, hi_open=True),
    "reward.energy_aware": ANY, "reward.k1": at_least(0), "reward.k2": at_least(0),
    "reward.weight_gamma": at_least(0), "reward.weight_epsilon": at_least(0), "reward.eta1": at_least(0),
    "reward.eta2": at_least(0), "reward.eta3": at_least(0), "reward.constant_weights": numbers(3),
    "reward.revisit_penalty": at_least(0), "reward.bump_penalty": at_least(0),
    "reward.guide_shaping": at_least(0), "reward.coverage_bonus": at_least(0),
    "reward.return_bonus": at_least(0), "reward.empty_battery_penalty": at_least(0),
    "reward.stranded_penalty": at_least(0), "reward.dock_bonus": at_least(0), "reward.home_shaping": at_least(0),
    # replay
    "replay.enabled": ANY, "replay.capacity": at_least(1), "replay.n_step": at_least(1),
    "replay.gamma": UNIT, "replay.time_decay": RATE, "replay.epsilon": above(0),
    "replay.batch_size": at_least(1), "replay.update_weight": ANY, "replay.replay_every": at_least(1),
    "replay.sampler": ANY, "replay.td_error_mix": at_least(0), "replay.importance_weights": ANY,
    # memory
    "memory.enabled": ANY, "memory.capacity": at_least(1), "memory.mu": numbers(3, lo=0.0),
    "memory.retrieve_k": at_least(1), "memory.window": at_least(1), "memory.repeat_limit": at_least(1),
    "memory.replace": ANY,
    # tabular
    "tabular.state": ANY, "tabular.battery_bins": at_least(0), "tabular.frontier_dist": at_least(1),
    "tabular.robots": at_least(1), "tabular.alpha": RATE, "tabular.gamma": UNIT,
    "tabular.epsilon_start": UNIT, "tabular.epsilon_end": UNIT, "tabular.epsilon_decay": RATE,
    "tabular.q_init": ANY, "tabular.recall_match": ANY, "tabular.eval_stuck": at_least(0),
    "tabular.distance_shaping": at_least(0), "tabular.loop_guard": ANY,
    # dqn
    "dqn.channels": numbers(positive_int=True, min_len=1), "dqn.hidden": at_least(1), "dqn.lr": above(0),
    "dqn.gamma": UNIT, "dqn.double_dqn": ANY, "dqn.loss": ANY, "dqn.target_update": ANY, "dqn.tau": RATE,
    "dqn.target_update_interval": at_least(1), "dqn.grad_clip": above(0), "dqn.eps_start": UNIT,
    "dqn.eps_end": UNIT, "dqn.eps_frames": at_least(1), "dqn.frames_per_batch": at_least(1),
    "dqn.updates_per_batch": at_least(1), "dqn.warmup_frames": at_least(0),
    "dqn.eval_random": eval_random_list, "dqn.eval_epsilon": UNIT, "dqn.eval_breaker": ANY,
    "dqn.threads": at_least(0), "dqn.mask_known_obstacles": ANY, "dqn.replay_ratio": at_least(0),
    "dqn.n_step": at_least(1), "dqn.fused_forward": ANY, "dqn.dueling": ANY,
    "dqn.eval_missions": eval_missions_list, "dqn.init_from": optional(checkpoint_path),
    "dqn.ignore_channels": channel_name_list, "dqn.guide_actions": ANY,
    "dqn.lr_end": optional(at_least(0)),
    # team
    "team.robots": numbers(positive_int=True, min_len=1), "team.teams": at_least(1), "team.generations": at_least(1),
    "team.population": at_least(1), "team.sigma": above(0), "team.lr": above(0), "team.init_from": checkpoint_path,
    "team.random_samples": at_least(0),
    "team.learn_window": ANY, "team.holdout_teams": at_least(1), "team.eval_every": at_least(1),
    "team.units": ANY, "team.grow_maps": ANY, "team.extend": optional(checkpoint_path), "team.extend_from": at_least(0),
    # train
    "train.episodes": at_least(1), "train.total_frames": at_least(1), "train.eval_every": at_least(0),
    "train.eval_episodes": at_least(1), "train.eval_maps": eval_maps_list,
    "train.checkpoint_every": at_least(0), "train.stop_at": at_least(0), "train.keep_best": ANY,
    # logging
    "logging.tensorboard": ANY, "logging.image_every": at_least(0), "logging.progress": ANY,
    # collector
    "collector.backend": ANY, "collector.workers": at_least(1), "collector.worker_cpus": above(0),
}


def _cross_checks(cfg: "Config") -> list[tuple[str, str]]:
    """Checks that involve two fields: ``[(key, problem)]``."""
    out = []
    if abs(sum(cfg.memory.mu) - 1.0) > 1e-6:
        out.append(("memory.mu", f"must be three numbers summing to 1, got {cfg.memory.mu}"))
    if cfg.tabular.epsilon_end > cfg.tabular.epsilon_start:
        out.append(("tabular.epsilon_end", f"must not exceed tabular.epsilon_start ({cfg.tabular.epsilon_start}), "
                                           f"got {cfg.tabular.epsilon_end}"))
    if cfg.dqn.eps_end > cfg.dqn.eps_start:
        out.append(("dqn.eps_end", f"must not exceed dqn.eps_start ({cfg.dqn.eps_start}), got {cfg.dqn.eps_end}"))
    if cfg.dqn.eval_breaker == "guide" and not cfg.env.obs_guide and cfg.mode == "dqn":
        out.append(("dqn.eval_breaker", "'guide' needs env.obs_guide: true"))
    if cfg.dqn.guide_actions and not cfg.env.obs_guide and cfg.mode == "dqn":
        out.append(("dqn.guide_actions", "needs env.obs_guide: true"))
    if cfg.env.obs_home_closer and not cfg.env.obs_home_guide:
        out.append(("env.obs_home_closer", "needs env.obs_home_guide: true"))
    if cfg.mode == "team" and max(cfg.team.robots) > 64:
        out.append(("team.robots", f"must be team sizes from 1 to 64, got {cfg.team.robots}"))
    if cfg.mode == "team" and cfg.team.extend is not None and (cfg.team.extend_from or min(cfg.team.robots)) < 2:
        out.append(("team.extend_from", "an extending run's weights are for teams of 2 or more robots: set it (or "
                                        f"team.robots) to 2 or more, got {cfg.team.extend_from}"))
    if cfg.mode == "team" and isinstance(cfg.env.budget_factor, list):
        out.append(("env.budget_factor", f"a team run takes one budget factor, got {cfg.env.budget_factor}"))
    if cfg.mode == "team" and cfg.env.map != "random":
        out.append(("env.map", "a team run trains on generated maps: must be 'random' (evaluate map files with "
                               "eval.py --robots K)"))
    if cfg.collector.backend == "direct" and cfg.collector.workers != 1:
        out.append(("collector.workers", f"backend 'direct' runs one worker, got {cfg.collector.workers}"))
    return out


def check_config(cfg: "Config", source: str = "<config>", overridden: frozenset = frozenset()) -> None:
    """Check every field of ``cfg`` against :data:`RULES` and the cross-field checks.

    Raises:
        InputError: the first bad value, as ``key: PROBLEM`` when the key came from a command-line
            override (in ``overridden``), else ``FILE: key: PROBLEM``.
    """
    problems = []
    for key, rule in RULES.items():
        group, _, name = key.rpartition(".")
        value = getattr(getattr(cfg, group) if group else cfg, name)
        problem = rule(value)
        if problem:
            problems.append((key, problem))
    if not problems:  # the cross-field checks read values of good types and ranges only
        problems += _cross_checks(cfg)
    if problems:
        key, problem = problems[0]
        raise InputError(key, problem) if key in overridden else InputError(source, f"{key}: {problem}")


def load_config(path: Optional[str | Path] = None, overrides: Optional[list[str]] = None,
                data: Optional[dict] = None) -> Config:
    """Load a :class:`Config` from a YAML file (or ``data``) plus ``group.key=value`` overrides.

    Every value is checked for its type and range (:data:`RULES`) before anything is built. A
    problem is an :class:`InputError` naming the file and the key (``FILE: key: PROBLEM``), or only
    the key (``key: PROBLEM``) when the value came from an override.

    Args:
        path: YAML file; ``None`` = all defaults. Its ``base:`` chain is resolved first
            (:func:`resolve_base`).
        overrides: command-line overrides, applied after the file (and its bases).
        data: an already-read mapping (e.g. a resumed run's resolved config); a ``base`` in it is
            read relative to ``path``.
    """
    source = str(path) if path is not None else "<defaults>"
    if data is None:
        data = read_yaml(path) if path is not None else {}
    elif "base" in data:
        data = resolve_base(data, source)
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    overridden = frozenset(item.split("=", 1)[0] for item in overrides or [] if "=" in item)
    apply_overrides(data, overrides or [], source="command line")
    try:
        cfg = from_dict(Config, data, source)
    except InputError as err:
        head, _, rest = err.problem.partition(":")
        if err.source == source and head in overridden:
            raise InputError(head, rest.strip()) from None
        if err.source == source and head.startswith("unknown key ") and head[12:] in overridden:
            raise InputError(head[12:], f"unknown key{rest[rest.index(' ('):] if ' (' in rest else ''}") from None
        raise
    check_config(cfg, source, overridden)
    return cfg
