"""Planning on the known map: the one breadth-first search of the project, in its forms.

* :func:`shortest_path` -- one robot, plain Python over the flattened known map (``bytes``), stopping
  at the first target: the classical baselines (:mod:`permqn.planners.classical`) walk its paths.
* :func:`nearest_target_moves` -- batched over robots in torch: the moves that start a shortest path
  to the nearest *target* (an unknown cell or a known-free cell not yet visited), and that path's
  length. The guide channel (:mod:`permqn.world.guide`), the guide-shaping reward and the tabular
  ``frontier_neighbours`` encoding (:func:`permqn.learners.tabular.frontier_direction`) read it.
* :func:`breadth_first_layers` -- one robot, plain Python: the layers of the search themselves (the
  cells at distance 1, 2, ...), for a caller that scores cells as they come and stops when no
  farther cell can win (the coordinated team planner, :mod:`permqn.planners.team`).
* :func:`first_moves` -- the same answer as :func:`nearest_target_moves` for one robot, in plain
  Python (a layered search carrying first-move bit masks), giving up past a cell budget: the guide's
  path for small CPU batches, where a near target costs a few cells instead of ~100 torch ops.

Both search 4-connected paths through cells that are not known obstacles (unknown cells count as
passable: the robot cannot know better), expanding neighbours in action order (up, down, left, right).

:func:`nearest_target_moves` is a wavefront grown from all targets at once: after ``d`` dilations the
reached set holds the cells at known-path distance ``<= d`` from a target, and a robot is decided at
the first dilation that reaches one of its 4-neighbours. It is grown first in a small window around
each robot: a path of length ``< r`` from a neighbour of the robot stays inside the ``(2r+1)^2``
window centred on the robot, so a robot whose nearest target is that close is decided exactly there,
at a cost independent of the map's area. Only the robots still undecided go on to a wider window and
finally to the whole grid (:func:`wavefront_moves`).
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch

from permqn.world.cells import FREE, MOVES, NEIGHBOUR_OFFSETS, OBSTACLE, UNKNOWN

#: Window radii of :func:`nearest_target_moves` before the whole-grid wavefront (ours).
DEFAULT_RADII = (4, 12)


def shortest_path(
    codes: bytes | Sequence[int],
    height: int,
    width: int,
    start: int,
    passable: Sequence[bool],
    target: Optional[Sequence[bool]] = None,
    goal: Optional[int] = None,
) -> Optional[list[int]]:
    """Shortest 4-connected path on a known map by breadth-first search (one robot).

    The search stops at the first target it reaches, so its cost is the number of cells closer
    than the nearest target, not the map size. Neighbours are expanded in action order (up,
    down, left, right), which fixes the tie-break between equally short paths.

    Args:
        codes: cell codes, row-major, ``height * width`` long (``known_map[b].numpy().tobytes()``).
        height: map rows.
        width: map columns.
        start: flat index ``row * width + col`` of the robot.
        passable: indexed by cell code: may the path pass through such a cell.
        target: indexed by cell code: is such a cell a target (reached even if not passable).
        goal: a flat cell index that is the target (e.g. the base); with ``target`` both count.

    Returns:
        The flat cells of the path after ``start``, ending at the nearest target (``[]`` if
        ``start`` is the goal), or ``None`` if no target is reachable.
    """
    if goal is not None and start == goal:
        return []
    parent = {start: -1}
    layer = [start]
    last = height * width - width  # first cell of the bottom row
    while layer:
        nxt = []
        for cell in layer:
            col = cell % width
            # Unrolled neighbour expansion (this loop is the hot path of every baseline).
            for nb, inside in (
                (cell - width, cell >= width),
                (cell + width, cell < last),
                (cell - 1, col > 0),
                (cell + 1, col < width - 1),
            ):
                if not inside or nb in parent:
                    continue
                code = codes[nb]
                if nb == goal or (target is not None and target[code]):
                    parent[nb] = cell
                    return _trace(parent, nb)
                if passable[code]:
                    parent[nb] = cell
                    nxt.append(nb)
        layer = nxt
    return None


def breadth_first_layers(codes: bytes | Sequence[int], height: int, width: int, start: int,
                         passable: Sequence[bool]):
    """Yield the layers of a breadth-first search from ``start``: lists of the flat cells at
    shortest-path distance 1, 2, ... through cells whose code is ``passable`` (neighbours in action
    order, so each layer is in the order :func:`shortest_path` meets its cells). The caller stops
    iterating when it has what it needs; the cost is the cells reached so far."""
    seen = bytearray(height * width)
    seen[start] = 1
    layer = [start]
    last = height * width - width
    while layer:
        nxt = []
        for cell in layer:
            col = cell % width
            for nb, inside in ((cell - width, cell >= width), (cell + width, cell < last), (cell - 1, col > 0),
                               (cell + 1, col < width - 1)):
                if inside and not seen[nb]:
                    seen[nb] = 1
                    if passable[codes[nb]]:
                        nxt.append(nb)
        if not nxt:
            return
        yield nxt
        layer = nxt


#: Cell codes (index) that are targets of the guide: unknown, or known free and not visited (the
#: known map's ``VISITED`` code marks visited cells).
_GUIDE_TARGET = tuple(code in (UNKNOWN, FREE) for code in range(4))


def first_moves(codes: bytes, height: int, width: int, start: int,
                max_cells: int = 4096) -> Optional[tuple[int, int]]:
    """One robot's :func:`nearest_target_moves`, by a breadth-first search in plain Python.

    ``codes`` is the known map with ``VISITED`` codes (``World.codes[b].numpy().tobytes()``). The
    search runs layer by layer from the robot; each reached cell carries the set of first moves
    (a bit mask in action order) of the shortest paths that reach it, so the first layer holding a
    target gives the answer: the union of its targets' masks and the layer's depth. Paths through
    the robot's own cell are never shorter, so the robot's cell is not entered again.

    Returns:
        ``(mask, dist)`` (bit ``a`` set = action ``a`` starts a shortest path; ``(0, 0)`` when no
        target is reachable), or ``None`` once more than ``max_cells`` cells were reached (the
        caller then uses the batched search): a near target costs a few cells, a far one is left
        to the torch wavefront.
    """
    r, c = divmod(start, width)
    layer: dict[int, int] = {}
    for a, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        rr, cc = r + dr, c + dc
        if 0 <= rr < height and 0 <= cc < width:
            q = rr * width + cc
            if codes[q] != OBSTACLE:
                layer[q] = 1 << a
    seen = set(layer)
    seen.add(start)
    last = height * width - width
    dist = 1
    while layer:
        mask = 0
        for q, m in layer.items():
            if _GUIDE_TARGET[codes[q]]:
                mask |= m
        if mask:
            return mask, dist
        if len(seen) > max_cells:
            return None
        nxt: dict[int, int] = {}
        for q, m in layer.items():
            col = q % width
            for nb, inside in ((q - width, q >= width), (q + width, q < last), (q - 1, col > 0),
                               (q + 1, col < width - 1)):
                if not inside:
                    continue
                if nb in nxt:
                    nxt[nb] |= m
                elif nb not in seen and codes[nb] != OBSTACLE:
                    nxt[nb] = m
        seen.update(nxt)
        layer = nxt
        dist += 1
    return 0, 0


def _trace(parent: dict, cell: int) -> list[int]:
    path = []
    while parent[cell] != -1:
        path.append(cell)
        cell = parent[cell]
    path.reverse()
    return path


# ----------------------------------------------------------------------------------------------
# Batched: first moves towards the nearest target
# ----------------------------------------------------------------------------------------------


def passable_and_target(codes: torch.Tensor, visited: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(passable, target)`` bool masks of cell codes: not a known obstacle / unknown or free unvisited.

    ``codes`` may be the env's known codes (with ``visited`` separate) or a known map where visited
    cells carry ``VISITED`` (then ``visited`` may be ``None``)."""
    passable = codes != OBSTACLE
    free = codes == FREE
    if visited is not None:
        free &= ~visited
    target = (codes == UNKNOWN) | free
    return passable, target


def _dilate(reached: torch.Tensor, passable: torch.Tensor) -> torch.Tensor:
    """One 4-neighbourhood dilation of ``reached`` ``[B, H, W]`` within ``passable``."""
    grown = reached.clone()
    grown[:, 1:] |= reached[:, :-1]
    grown[:, :-1] |= reached[:, 1:]
    grown[:, :, 1:] |= reached[:, :, :-1]
    grown[:, :, :-1] |= reached[:, :, 1:]
    return grown & passable


def wavefront_moves(passable: torch.Tensor, target: torch.Tensor, pos: torch.Tensor,
                    check_every: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """First moves and path length to the nearest target, by a wavefront over the whole grid.

    Args:
        passable: bool ``[B, H, W]``, cells a path may pass through.
        target: bool ``[B, H, W]``, the targets (only passable ones count).
        pos: long ``[B, 2]``, the robots.
        check_every: iterations between the (synchronising) checks for early stopping.

    Returns:
        ``(moves, dist)``: bool ``[B, 4]`` (action order), the moves that start a shortest path, and
        long ``[B]``, its length (1 = a neighbour is a target); all False and 0 when no target is
        reachable. The Python loop runs over wavefront depth, never over robots or cells.
    """
    B, H, W = passable.shape
    dev = passable.device
    reached = passable & target
    nb = pos[:, None, :] + MOVES.to(dev)[None]
    nin = (nb[..., 0] >= 0) & (nb[..., 0] < H) & (nb[..., 1] >= 0) & (nb[..., 1] < W)
    flat = nb[..., 0].clamp(0, H - 1) * W + nb[..., 1].clamp(0, W - 1)
    moves = torch.zeros(B, 4, dtype=torch.bool, device=dev)
    dist = torch.zeros(B, dtype=torch.long, device=dev)
    decided = torch.zeros(B, dtype=torch.bool, device=dev)
    prev_count = -1
    for it in range(H * W):
        hit = reached.view(B, -1).gather(1, flat) & nin
        new = hit.any(-1) & ~decided
        moves = torch.where(new[:, None], hit, moves)
        dist = torch.where(new, it + 1, dist)
        decided |= new
        if it % check_every == check_every - 1:
            count = int(reached.sum())
            if bool(decided.all()) or count == prev_count:
                break
            prev_count = count
        reached = _dilate(reached, passable)
    return moves, dist


def distance_field(passable: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Shortest 4-connected path lengths (long ``[B, H, W]``) from each robot ``pos`` ``[B, 2]`` to every
    cell through ``passable`` (bool ``[B, H, W]``) cells, by the same wavefront as
    :func:`wavefront_moves`; -1 where a cell cannot be reached (or is not passable)."""
    B, H, W = passable.shape
    reached = torch.zeros_like(passable)
    idx = torch.arange(B, device=passable.device)
    reached[idx, pos[:, 0], pos[:, 1]] = True
    dist = torch.where(reached, 0, -1).long()
    for it in range(1, H * W):
        grown = _dilate(reached, passable)
        new = grown & ~reached
        if not bool(new.any()):
            break
        dist[new] = it
        reached = grown
    return dist


def _window(codes: torch.Tensor, visited: Optional[torch.Tensor], pos: torch.Tensor, radius: int):
    """``(passable, target)`` of the ``(2r+1)^2`` windows centred on ``pos`` (off-map: neither)."""
    B, H, W = codes.shape
    dev = codes.device
    off = torch.arange(-radius, radius + 1, device=dev)
    rows, cols = pos[:, 0:1] + off, pos[:, 1:2] + off
    valid = ((rows >= 0) & (rows < H))[:, :, None] & ((cols >= 0) & (cols < W))[:, None, :]
    flat = (rows.clamp(0, H - 1) * W)[:, :, None] + cols.clamp(0, W - 1)[:, None, :]
    flat = flat + (torch.arange(B, device=dev) * (H * W))[:, None, None]
    wcodes = codes.reshape(-1).take(flat)
    wvis = None if visited is None else visited.reshape(-1).take(flat)
    passable, target = passable_and_target(wcodes, wvis)
    return passable & valid, target & valid


def nearest_target_moves(codes: torch.Tensor, pos: torch.Tensor, visited: Optional[torch.Tensor] = None,
                         radii: Sequence[int] = DEFAULT_RADII, check_every: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """First moves and length of a shortest known path from each robot to its nearest target.

    Exactly :func:`wavefront_moves` on ``passable_and_target(codes, visited)``, computed in growing
    windows around the robots (see the module docstring): a robot whose nearest target is within
    ``r - 1`` moves of one of its neighbours costs one ``(2r+1)^2`` window, whatever the map's size.

    Args:
        codes: int8 ``[B, H, W]`` cell codes (known map).
        pos: long ``[B, 2]``.
        visited: optional bool ``[B, H, W]`` (when ``codes`` keeps visited cells as ``FREE``).
        radii: window radii tried in turn, for the robots still undecided, before the whole grid.
        check_every: dilations between the (synchronising) checks whether every robot is decided.

    Returns:
        ``(moves, dist)`` as :func:`wavefront_moves`.
    """
    B, H, W = codes.shape
    dev = codes.device
    moves = torch.zeros(B, 4, dtype=torch.bool, device=dev)
    dist = torch.zeros(B, dtype=torch.long, device=dev)
    todo = torch.arange(B, device=dev)
    for radius in radii:
        if radius < 1 or 2 * radius + 1 > max(H, W) or todo.numel() == 0:
            continue
        sub_codes = codes if todo.numel() == B else codes[todo]
        sub_vis = None if visited is None else (visited if todo.numel() == B else visited[todo])
        passable, reached = _window(sub_codes, sub_vis, pos[todo], radius)
        reached &= passable
        n = todo.numel()
        k = radius
        # Neighbours of the centre (k, k) in action order, as flat window indices.
        w = 2 * radius + 1
        nflat = torch.tensor([(k - 1) * w + k, (k + 1) * w + k, k * w + k - 1, k * w + k + 1], device=dev)
        m = torch.zeros(n, 4, dtype=torch.bool, device=dev)
        d = torch.zeros(n, dtype=torch.long, device=dev)
        decided = torch.zeros(n, dtype=torch.bool, device=dev)
        for it in range(radius):  # exact while the distance from a neighbour is < radius
            hit = reached.view(n, -1)[:, nflat]
            new = hit.any(-1) & ~decided
            m = torch.where(new[:, None], hit, m)
            d = torch.where(new, it + 1, d)
            decided |= new
            if it == radius - 1 or (it % check_every == check_every - 1 and bool(decided.all())):
                break
            reached = _dilate(reached, passable)
        moves[todo] = m
        dist[todo] = d
        todo = todo[~decided]
    if todo.numel():
        sub_codes = codes if todo.numel() == B else codes[todo]
        sub_vis = None if visited is None else (visited if todo.numel() == B else visited[todo])
        passable, target = passable_and_target(sub_codes, sub_vis)
        m, d = wavefront_moves(passable, target, pos[todo], check_every=4)
        moves[todo] = m
        dist[todo] = d
    return moves, dist
