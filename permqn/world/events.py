"""What one step of the world did (:class:`Events`) and how each episode stands (:class:`Outcome`):
the records :class:`permqn.world.core.World` and its compiled kernels (:mod:`permqn.world.kernels`)
both return, kept apart so that neither imports the other for them."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Events:
    """What one step did, per robot (``[B]`` tensors unless noted).

    ``touched`` (long ``[B, K]`` flat cell indices ``row * W + col``) lists the cells whose knowledge
    may have changed this step, with ``touched_old`` (the known-map codes before the step, int8, visited
    = ``VISITED``) and ``touched_first`` (False on a repeated cell); the incremental views use them.
    """

    moved: torch.Tensor
    bump: torch.Tensor
    new_cell: torch.Tensor
    revisit: torch.Tensor
    cost: torch.Tensor
    p_prev: torch.Tensor
    touched: torch.Tensor
    touched_old: torch.Tensor
    touched_first: torch.Tensor


@dataclass
class Outcome:
    """Episode end per robot (bool ``[B]``): ``terminated`` (success or an empty battery, and with a
    mission a dock at the base or stranding: :func:`permqn.world.missions.mission_end`) and ``truncated``
    (the step limit, not terminated), with their parts; ``stranded`` is all False without a mission."""

    full: torch.Tensor
    at_base: torch.Tensor
    empty: torch.Tensor
    success: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    stranded: torch.Tensor
