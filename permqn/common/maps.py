"""Grid maps: loading map files, generating random maps, and the connectivity helpers.

A map is a 2-D ``numpy`` bool array ``[H, W]`` in which ``True`` is an obstacle and ``False`` a free
cell. Cell ``(r, c)`` is row ``r`` (counted from the top of the file or image) and column ``c``
(counted from the left); the robot moves between 4-connected free cells (docs/spec.md#world).

File formats understood by :func:`load_map`, chosen by the file extension (case-insensitive):

``.map``
    The MovingAI pathfinding benchmark format (Sturtevant, "Benchmarks for Grid-Based
    Pathfinding", 2012): a header ``type octile`` / ``height H`` / ``width W`` / ``map`` (the
    ``type``, ``height`` and ``width`` lines in any order; a missing ``type`` line is read as
    ``octile``, since published copies of the maps often drop it) followed by exactly ``H`` rows
    of exactly ``W`` characters. ``.`` and ``G`` are free; ``@ O T S W`` are obstacles. MovingAI
    itself lets some agents cross swamp ``S`` and water ``W``; this project (docs/spec.md#maps)
    treats both as obstacles. Any other character inside a row is an error. Trailing spaces and
    tabs at the end of a line, blank lines after the last row, a last line without a newline and
    Windows (CRLF) line endings are accepted.

``.yaml`` / ``.yml``
    A ROS ``map_server`` map: a YAML mapping with ``image`` (the image file, relative to the YAML
    file unless absolute), ``occupied_thresh`` and ``free_thresh`` (required), and optionally
    ``negate`` (0 or 1, default 0), ``mode`` (``trinary`` or ``scale``; ``raw`` is rejected),
    ``resolution`` (metres per pixel, read by ``cell_size``) and ``origin`` (accepted and
    ignored: this project works in cells). Any other
    key is an error, so a misspelt key is reported instead of silently ignored. The image is a
    PGM (``P5`` binary or ``P2`` plain, 8- or 16-bit) or anything Pillow reads (``.png``, ...).
    Each pixel value ``v`` (maximum ``maxval``, 255 for 8-bit) becomes an occupancy probability as
    in ROS: ``p = (maxval - v) / maxval`` if ``negate`` is 0, else ``p = v / maxval``. ``p >
    occupied_thresh`` is an obstacle, ``p < free_thresh`` is free, and a cell in between is
    *unknown* in ROS: here it is treated as an obstacle (a robot must not plan through space
    nobody has seen). Colour pixels are averaged over their colour channels first, as
    ``map_server`` does; an alpha channel is ignored.

``.npy``
    A 2-D numpy array, bool or numeric: nonzero (``True``) is an obstacle. Saved with
    ``numpy.save``; object arrays (pickles) are refused.

``.png`` (and a bare ``.pgm``)
    A grayscale image: a dark pixel (value below 128 of 255, i.e. below half of the maximum for
    16-bit images) is an obstacle, a light one is free. Colour images are averaged over their
    colour channels.

Coarsening (``cell_size``): maps come at their scanner's resolution (the turtlebot3 example is
384x384 pixels of 5 cm), far finer than a robot. :func:`load_map` with ``cell_size`` groups
``k x k`` pixels into one cell, ``k = cell_size / resolution`` for a ROS map (metres against the
YAML's ``resolution``; it must come out a whole number) and ``k = cell_size`` (a whole number of
pixels) for every other format. A coarse cell is free only if all its pixels are; a partial block at
the right or bottom edge counts its missing pixels as obstacles (:func:`coarsen`).

Every problem with a file (missing file, unknown extension, malformed header, wrong row length,
unknown character, bad YAML key or value, missing or unreadable image, not 2-D, empty) raises
:class:`~permqn.common.errors.InputError` naming the file, so the command-line tools can print one line.

Random maps (:class:`RandomMaps`) are drawn from a ``torch.Generator`` so that a seed reproduces
them. Only the 4-connected free component containing the base is coverable
(:func:`coverable_mask`); an unreachable pocket may exist and is simply never counted.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch
import yaml
from scipy import ndimage

from permqn.common.errors import InputError

__all__ = [
    "read_map_source",
    "load_map",
    "coarsen",
    "estimate_env_bytes",
    "check_memory",
    "validate_map",
    "largest_component",
    "coverable_mask",
    "pick_start",
    "RandomMaps",
    "list_maps",
    "map_name",
    "shipped_map",
]

PathLike = Union[str, Path]

#: MovingAI characters: free ones and obstacle ones (docs/spec.md#maps).
MOVINGAI_FREE = frozenset(".G")
MOVINGAI_OBSTACLE = frozenset("@OTSW")

#: Extensions :func:`list_maps` picks up when it expands a directory.
DIRECTORY_EXTENSIONS = (".map", ".yaml", ".yml", ".npy", ".png")

_IMAGE_EXTENSIONS_ALONE = (".png", ".pgm")
_ROS_KEYS_REQUIRED = ("image", "occupied_thresh", "free_thresh")
_ROS_KEYS_OPTIONAL = ("negate", "mode", "resolution", "origin")
_MAPS_DIR = Path(__file__).resolve().parents[1] / "data" / "maps"  # permqn/data/maps
# Largest width/height accepted from a header before allocating anything (a corrupt header must
# not make us allocate gigabytes).
_MAX_SIDE = 1 << 15


def _short(text: str, limit: int = 40) -> str:
    """``repr`` of a piece of a user's file, cut to ``limit`` characters for a one-line message."""
    return repr(text if len(text) <= limit else text[:limit] + "...")


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def load_map(path: PathLike, cell_size: Optional[float] = None) -> np.ndarray:
    """Read a map file into a bool obstacle grid.

    Args:
        path: a ``.map`` (MovingAI), ``.yaml``/``.yml`` (ROS ``map_server``), ``.npy``, ``.png`` or
            ``.pgm`` file; see the module docstring for each format's conventions.
        cell_size: coarsen to robot-sized cells: metres for a ROS map (against its
            ``resolution``), else a whole number of pixels; ``None`` = as stored.

    Returns:
        A C-contiguous ``np.ndarray`` of dtype bool and shape ``[H, W]``, ``True`` = obstacle.

    Raises:
        InputError: naming ``path`` and the problem, for anything wrong with the file.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a directory, expected a map file")
    ext = path.suffix.lower()
    resolution = None
    if ext == ".map":
        grid = _load_movingai(path)
    elif ext in (".yaml", ".yml"):
        grid, resolution = _load_ros(path)
    elif ext == ".npy":
        grid = _load_npy(path)
    elif ext in _IMAGE_EXTENSIONS_ALONE:
        try:
            values, maxval = _read_image(path)
        except _ImageProblem as err:
            raise InputError(path, str(err)) from None
        # v < 128 on the 0-255 scale; v * 255 < 127.5 * maxval is the same test for 8-bit
        # integers and extends it to 16-bit images without float round-off at the boundary.
        grid = values * 255.0 < 127.5 * maxval
    else:
        raise InputError(
            path,
            f"unknown map extension {path.suffix!r} "
            "(expected .map, .yaml, .yml, .npy, .png or .pgm)",
        )
    if grid.size == 0:
        raise InputError(path, "the map is empty")
    if cell_size is not None:
        grid = coarsen(grid, _factor(path, cell_size, resolution))
    return np.ascontiguousarray(grid, dtype=bool)


def _factor(path: Path, cell_size: float, resolution: Optional[float]) -> int:
    """Pixels per coarse cell side for ``cell_size`` (see the module docstring)."""
    if isinstance(cell_size, bool) or not isinstance(cell_size, numbers.Real) or not cell_size > 0:
        raise InputError(path, f"cell_size must be a positive number, got {cell_size!r}")
    if resolution is not None:
        k = cell_size / resolution
        what = f"cell_size {cell_size} m is {k:g} pixels of {resolution} m"
    else:
        k = cell_size
        what = f"cell_size {cell_size} (pixels, this format has no resolution)"
    if abs(k - round(k)) > 1e-6 * max(1.0, k) or round(k) < 1:
        raise InputError(path, f"{what}: it must be a whole number of pixels >= 1")
    return int(round(k))


def coarsen(obstacle: np.ndarray, factor: int) -> np.ndarray:
    """Group ``factor x factor`` pixels into one cell, free only if all its pixels are free.

    Args:
        obstacle: bool ``[H, W]``, ``True`` = obstacle.
        factor: pixels per cell side (>= 1); partial blocks at the bottom/right edge are padded
            with obstacle pixels, so such a cell is an obstacle.

    Returns:
        bool ``[ceil(H / factor), ceil(W / factor)]``.
    """
    if factor == 1:
        return np.asarray(obstacle, dtype=bool)
    H, W = obstacle.shape
    h, w = -(-H // factor), -(-W // factor)
    padded = np.ones((h * factor, w * factor), dtype=bool)
    padded[:H, :W] = obstacle
    return padded.reshape(h, factor, w, factor).any(axis=(1, 3))


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror or err}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (invalid UTF-8)") from None


def _load_movingai(path: Path) -> np.ndarray:
    """Parse a MovingAI ``.map`` file (header, then ``height`` rows of ``width`` characters)."""
    # trailing blanks (and the CR of CRLF files) are not part of a row
    lines = [line.rstrip(" \t\r") for line in _read_text(path).splitlines()]
    if not any(line.strip() for line in lines):
        raise InputError(path, "empty file")

    header: dict[str, str] = {}
    map_line = None
    for i, line in enumerate(lines):
        words = line.split()
        if len(words) == 1 and words[0].lower() == "map":
            map_line = i
            break
        if len(words) != 2 or words[0].lower() not in ("type", "height", "width"):
            raise InputError(
                path,
                f"malformed header line {i + 1} {_short(line)} "
                "(expected 'type octile', 'height H', 'width W', then 'map')",
            )
        key = words[0].lower()
        if key in header:
            raise InputError(path, f"header line {i + 1}: duplicate {key!r}")
        header[key] = words[1]
    if map_line is None:
        raise InputError(path, "header has no 'map' line")
    header.setdefault("type", "octile")  # published copies often drop it (module docstring)
    for key in ("height", "width"):
        if key not in header:
            raise InputError(path, f"header has no {key!r} line")
    if header["type"].lower() != "octile":
        raise InputError(path, f"unsupported map type {header['type']!r} (expected 'octile')")
    size = {}
    for key in ("height", "width"):
        try:
            value = int(header[key])
        except ValueError:
            value = 0
        if not 1 <= value <= _MAX_SIDE:
            raise InputError(
                path, f"header {key} must be an integer from 1 to {_MAX_SIDE}, got {header[key]!r}"
            )
        size[key] = value
    height, width = size["height"], size["width"]

    rows = lines[map_line + 1 :]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) != height:
        raise InputError(path, f"header says height {height} but the map has {len(rows)} rows")
    first_row_line = map_line + 2  # 1-based line number of map row 0
    for r, row in enumerate(rows):
        if len(row) != width:
            raise InputError(
                path,
                f"map row {r} (line {first_row_line + r}) has {len(row)} characters, "
                f"header says width {width}",
            )
    joined = "".join(rows)
    unknown = set(joined) - MOVINGAI_FREE - MOVINGAI_OBSTACLE
    if unknown:
        k = min(joined.index(ch) for ch in unknown)
        r, c = divmod(k, width)
        raise InputError(
            path,
            f"unknown character {joined[k]!r} at row {r}, column {c} (line {first_row_line + r}); "
            "expected one of . G @ O T S W",
        )
    chars = np.frombuffer(joined.encode("ascii"), dtype=np.uint8).reshape(height, width)
    return ~np.isin(chars, [ord(ch) for ch in MOVINGAI_FREE])


def _load_npy(path: Path) -> np.ndarray:
    """Read a 2-D bool or numeric ``.npy`` array; nonzero = obstacle.

    The array is memory-mapped first, so its shape is checked before anything is read.
    """
    try:
        arr = np.load(path, allow_pickle=False, mmap_mode="r")
    except Exception as err:  # numpy's header parser raises many types (ValueError, TokenError, ...)
        raise InputError(path, f"not a readable .npy array ({err})") from None
    if not isinstance(arr, np.ndarray):
        # np.load returns an NpzFile for a zip archive saved under a .npy name.
        close = getattr(arr, "close", None)
        if close is not None:
            close()
        raise InputError(path, "not a single .npy array (an .npz archive?)")
    if arr.ndim != 2:
        raise InputError(path, f"expected a 2-D array, got shape {tuple(arr.shape)}")
    if arr.size == 0:
        raise InputError(path, f"the array is empty (shape {tuple(arr.shape)})")
    if max(arr.shape) > _MAX_SIDE:
        raise InputError(path, f"array of shape {tuple(arr.shape)} exceeds {_MAX_SIDE} cells per side")
    try:
        arr = np.array(arr)  # read it now (from the memory map)
    except Exception as err:
        raise InputError(path, f"not a readable .npy array ({err})") from None
    if arr.dtype == bool:
        return arr.astype(bool, copy=True)
    if np.issubdtype(arr.dtype, np.integer):
        return arr != 0
    if np.issubdtype(arr.dtype, np.floating):
        if np.isnan(arr).any():
            raise InputError(path, "the array contains NaN")
        return arr != 0
    raise InputError(path, f"unsupported array dtype {arr.dtype} (expected bool or numeric)")


def _load_ros(path: Path) -> tuple[np.ndarray, Optional[float]]:
    """Read a ROS ``map_server`` YAML file and the image it names (ROS occupancy semantics)."""
    try:
        meta = yaml.safe_load(_read_text(path))
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        line = f" at line {where.line + 1}" if where is not None else ""
        raise InputError(path, f"invalid YAML{line}") from None
    if not isinstance(meta, dict):
        raise InputError(
            path, "expected a YAML mapping with 'image', 'occupied_thresh' and 'free_thresh'"
        )
    unknown = sorted(str(k) for k in meta if k not in _ROS_KEYS_REQUIRED + _ROS_KEYS_OPTIONAL)
    if unknown:
        raise InputError(
            path,
            f"unknown key {unknown[0]!r} (allowed: {', '.join(_ROS_KEYS_REQUIRED + _ROS_KEYS_OPTIONAL)})",
        )
    for key in _ROS_KEYS_REQUIRED:
        if key not in meta:
            raise InputError(path, f"missing key {key!r}")

    image = meta["image"]
    if not isinstance(image, str) or not image.strip():
        raise InputError(path, f"'image' must be a file name, got {image!r}")
    thresholds = {}
    for key in ("occupied_thresh", "free_thresh"):
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 <= value <= 1.0:
            raise InputError(path, f"{key!r} must be a number in [0, 1], got {value!r}")
        thresholds[key] = float(value)
    occupied, free = thresholds["occupied_thresh"], thresholds["free_thresh"]
    if free > occupied:
        raise InputError(
            path, f"'free_thresh' ({free}) must not exceed 'occupied_thresh' ({occupied})"
        )
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or not isinstance(negate, (int, bool)):
        raise InputError(path, f"'negate' must be 0 or 1, got {negate!r}")
    resolution = meta.get("resolution")
    if resolution is not None and (isinstance(resolution, bool) or not isinstance(resolution, numbers.Real)
                                   or not 0 < resolution < math.inf):
        raise InputError(path, f"'resolution' must be a positive number (metres per pixel), got {resolution!r}")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale"):
        raise InputError(
            path, f"unsupported 'mode' {mode!r} (expected 'trinary' or 'scale'; 'raw' is not supported)"
        )

    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    if not image_path.is_file():
        raise InputError(path, f"image {image!r} not found (looked for {image_path})")
    try:
        values, maxval = _read_image(image_path)
    except _ImageProblem as err:
        raise InputError(path, f"image {image!r}: {err}") from None

    if negate:
        p = values / maxval
    else:
        p = (maxval - values) / maxval
    obstacle = p > occupied
    is_free = (p < free) & ~obstacle
    # Neither free nor occupied = ROS "unknown": an obstacle here (module docstring).
    return ~is_free, resolution


class _ImageProblem(Exception):
    """An image could not be read; the caller decides which file the message names."""


def _read_image(path: Path) -> tuple[np.ndarray, int]:
    """Read a grayscale image as ``(values, maxval)``: float64 ``[H, W]`` in ``[0, maxval]``.

    PGM (``P5``/``P2``) is parsed here; anything else goes through Pillow. Colour pixels become the
    mean of their colour channels (ROS ``map_server`` does the same); alpha is ignored.
    """
    if path.suffix.lower() == ".pgm":
        return _read_pgm(path)
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a declared dependency
        raise _ImageProblem("reading this image needs Pillow (pip install pillow)") from None
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode in ("I;16", "I;16L", "I;16B", "I"):
                values = np.asarray(img, dtype=np.float64)
                maxval = 65535
            elif mode in ("L", "LA", "1"):
                values = np.asarray(img.convert("L"), dtype=np.float64)
                maxval = 255
            else:
                rgb = np.asarray(img.convert("RGB"), dtype=np.float64)
                values = rgb.mean(axis=2)
                maxval = 255
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as err:
        raise _ImageProblem(f"not a readable image ({err})") from None
    if values.ndim != 2 or values.size == 0:
        raise _ImageProblem(f"expected a non-empty 2-D image, got shape {values.shape}")
    return values, maxval


def _read_pgm(path: Path) -> tuple[np.ndarray, int]:
    """Parse a binary (``P5``) or plain (``P2``) PGM file with numpy (8- or 16-bit samples)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise _ImageProblem(f"cannot read: {err.strerror or err}") from None
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        if magic in (b"P1", b"P3", b"P4", b"P6"):
            raise _ImageProblem("only grayscale PGM (P2 or P5) is supported")
        raise _ImageProblem("not a PGM file (it must start with P5 or P2)")

    pos = 2
    tokens: list[int] = []
    while len(tokens) < 3:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos >= len(data):
            raise _ImageProblem("truncated PGM header")
        if data[pos : pos + 1] == b"#":
            end = data.find(b"\n", pos)
            pos = len(data) if end < 0 else end + 1
            continue
        start = pos
        while pos < len(data) and data[pos : pos + 1].isdigit():
            pos += 1
        if start == pos or (pos < len(data) and not data[pos : pos + 1].isspace()):
            raise _ImageProblem("malformed PGM header (expected width, height and maxval)")
        tokens.append(int(data[start:pos]))
    width, height, maxval = tokens
    if not (1 <= width <= _MAX_SIDE and 1 <= height <= _MAX_SIDE):
        raise _ImageProblem(f"bad PGM size {width}x{height}")
    if not 1 <= maxval <= 65535:
        raise _ImageProblem(f"bad PGM maxval {maxval} (expected 1 to 65535)")
    count = width * height

    if magic == b"P5":
        raster = data[pos + 1 :]  # exactly one whitespace byte follows maxval
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        need = count * dtype.itemsize
        if len(raster) < need:
            raise _ImageProblem(f"truncated PGM data ({len(raster)} of {need} bytes)")
        values = np.frombuffer(raster[:need], dtype=dtype).astype(np.float64)
    else:
        text = data[pos:].decode("ascii", errors="replace")
        words = [w for line in text.splitlines() for w in line.split("#", 1)[0].split()]
        if len(words) != count:
            raise _ImageProblem(f"expected {count} PGM samples, found {len(words)}")
        try:
            values = np.array([int(w) for w in words], dtype=np.float64)
        except ValueError:
            raise _ImageProblem("non-integer PGM sample") from None
    if values.max(initial=0) > maxval:
        raise _ImageProblem(f"PGM sample above maxval {maxval}")
    return values.reshape(height, width), maxval


# ----------------------------------------------------------------------------------------------
# Memory guard
# ----------------------------------------------------------------------------------------------

#: Bytes one env of a batch takes per map cell (its state grids, observation pooling and guide).
#: Measured: 22 bytes/cell/env for a 1024x1024 map, batch 4, after reset and 3 steps (RSS delta,
#: with and without the guide); rounded up to cover the peaks of a step.
BYTES_PER_CELL = 32
#: Share of the machine's memory a run may plan to use when no limit is given (ours).
DEFAULT_MEMORY_SHARE = 0.5
#: Bytes per cell of a generated map held until it is evaluated (:meth:`RandomMaps.sample`: the
#: map and its in-map mask, one bool each).
GENERATED_BYTES_PER_CELL = 2


def estimate_env_bytes(height: int, width: int, batch: int) -> int:
    """Estimated memory of a :class:`~permqn.envs.coverage.CoverageEnv` of ``batch`` envs on an
    ``height x width`` map: ``BYTES_PER_CELL * height * width * max(batch, 1)``."""
    return BYTES_PER_CELL * int(height) * int(width) * max(int(batch), 1)


def machine_memory_bytes() -> Optional[int]:
    """Physical memory of this machine, or ``None`` where it cannot be told."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(height: int, width: int, batch: int, limit_gb: Optional[float] = None,
                 source: object = "map", generated: int = 0) -> int:
    """Stop before allocating an env whose estimated memory exceeds the limit.

    Args:
        height, width: the map's size in cells (after coarsening).
        batch: envs stepped together.
        limit_gb: the limit in GiB; ``None`` = :data:`DEFAULT_MEMORY_SHARE` of the machine's memory
            (no check where that cannot be told).
        source: what the error names (the map file, or the config key).
        generated: generated maps of this size drawn at once and held beside the env (eval.py's
            ``--random`` count; :data:`GENERATED_BYTES_PER_CELL` each cell).

    Returns:
        The estimate in bytes.

    Raises:
        InputError: ``needs about X GiB for a HxW map x B envs, above the limit of Y GiB``.
    """
    need = estimate_env_bytes(height, width, batch) + GENERATED_BYTES_PER_CELL * int(height) * int(width) * int(generated)
    if limit_gb is None:
        total = machine_memory_bytes()
        limit = None if total is None else DEFAULT_MEMORY_SHARE * total
        how = f"{DEFAULT_MEMORY_SHARE:.0%} of this machine's memory; set env.memory_limit_gb or --memory-limit-gb"
    else:
        limit = float(limit_gb) * 2**30
        how = "env.memory_limit_gb / --memory-limit-gb"
    if limit is not None and need > limit:
        raise InputError(
            source,
            f"needs about {need / 2**30:.1f} GiB for a {height}x{width} map x {max(batch, 1)} envs"
            f"{f' and {generated} generated maps' if generated else ''}, "
            f"above the limit of {limit / 2**30:.1f} GiB ({how}); use a smaller map, batch or a "
            "coarser cell_size",
        )
    return need


# ----------------------------------------------------------------------------------------------
# Validation and connectivity
# ----------------------------------------------------------------------------------------------


def validate_map(
    obstacle: np.ndarray, source: object, start: Optional[Sequence[int]] = None
) -> None:
    """Check that a map can host an episode, raising a user-facing error if not.

    Args:
        obstacle: bool ``[H, W]`` grid, ``True`` = obstacle.
        source: what to name in the error (the map file, or e.g. ``"--start"``).
        start: an optional base cell ``(row, col)`` to check as well.

    Raises:
        InputError: ``(source, "no free cell")`` if every cell is an obstacle; ``start (r, c) is out
            of bounds ...`` or ``start (r, c) is on an obstacle`` for a bad ``start``.
    """
    obstacle = np.asarray(obstacle, dtype=bool)
    if obstacle.ndim != 2 or obstacle.size == 0:
        raise InputError(source, f"expected a non-empty 2-D map, got shape {tuple(obstacle.shape)}")
    if obstacle.all():
        raise InputError(source, "no free cell")
    if start is None:
        return
    try:
        r, c = start
        ok = all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (r, c))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(source, f"start must be two integers (row, col), got {start!r}")
    r, c = int(r), int(c)
    height, width = obstacle.shape
    if not (0 <= r < height and 0 <= c < width):
        raise InputError(
            source, f"start ({r}, {c}) is out of bounds for a {height}x{width} map"
        )
    if obstacle[r, c]:
        raise InputError(source, f"start ({r}, {c}) is on an obstacle")


def _label_free(obstacle: np.ndarray) -> tuple[np.ndarray, int]:
    """Label the 4-connected components of free cells (scipy's default 2-D structure is the cross)."""
    obstacle = np.asarray(obstacle, dtype=bool)
    if obstacle.ndim != 2:
        raise ValueError(f"expected a 2-D obstacle grid, got shape {obstacle.shape}")
    labels, count = ndimage.label(~obstacle)
    return labels, count


def largest_component(obstacle: np.ndarray) -> np.ndarray:
    """Mask of the largest 4-connected component of free cells.

    Args:
        obstacle: bool ``[H, W]`` grid, ``True`` = obstacle.

    Returns:
        bool ``[H, W]``, ``True`` on the cells of the largest free component. On a tie the
        component met first in row-major order wins (deterministic). All ``False`` if the map has
        no free cell.
    """
    labels, count = _label_free(obstacle)
    if count == 0:
        return np.zeros(labels.shape, dtype=bool)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0  # label 0 = obstacles
    return labels == int(np.argmax(sizes))


def coverable_mask(obstacle: np.ndarray, base: Sequence[int]) -> np.ndarray:
    """The coverable cells: the 4-connected free component containing ``base`` (docs/spec.md#world).

    Args:
        obstacle: bool ``[H, W]`` grid, ``True`` = obstacle.
        base: the base cell ``(row, col)``; must be a free cell inside the map.

    Returns:
        bool ``[H, W]``, ``True`` on every free cell reachable from ``base`` (``base`` included).

    Raises:
        ValueError: if ``base`` is outside the map or on an obstacle (check user input first with
            :func:`validate_map`).
    """
    obstacle = np.asarray(obstacle, dtype=bool)
    r, c = (int(v) for v in base)
    height, width = obstacle.shape
    if not (0 <= r < height and 0 <= c < width):
        raise ValueError(f"base ({r}, {c}) is outside the {height}x{width} map")
    if obstacle[r, c]:
        raise ValueError(f"base ({r}, {c}) is on an obstacle")
    labels, _ = _label_free(obstacle)
    return labels == labels[r, c]


def pick_start(obstacle: np.ndarray, rng: np.random.Generator) -> tuple[int, int]:
    """A uniformly random cell of the largest free component (the default base, docs/spec.md#world).

    Args:
        obstacle: bool ``[H, W]`` grid, ``True`` = obstacle.
        rng: the numpy generator to draw from (seeded by the caller for reproducibility).

    Returns:
        ``(row, col)`` as Python ints.

    Raises:
        ValueError: if the map has no free cell.
    """
    cells = np.argwhere(largest_component(obstacle))
    if len(cells) == 0:
        raise ValueError("the map has no free cell")
    r, c = cells[int(rng.integers(len(cells)))]
    return int(r), int(c)


# ----------------------------------------------------------------------------------------------
# Random maps
# ----------------------------------------------------------------------------------------------


def _int_range(name: str, value: object) -> tuple[int, int]:
    """``value`` (an int or an inclusive ``(lo, hi)`` pair) as ``(lo, hi)``, sizes >= 2."""
    pair = tuple(value) if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2 or not all(
        isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in pair
    ):
        raise InputError(name, f"must be an int or a (lo, hi) pair of ints, got {value!r}")
    lo, hi = int(pair[0]), int(pair[1])
    if lo < 2 or hi < lo:
        raise InputError(name, f"must be >= 2 (and lo <= hi for a range), got {value!r}")
    return lo, hi


def _density_range(value: object) -> tuple[float, float]:
    """``value`` (a float or a uniform ``(lo, hi)`` range) as ``(lo, hi)``, both in [0, 1)."""
    pair = tuple(value) if isinstance(value, (tuple, list)) else (value, value)
    if len(pair) != 2 or not all(
        isinstance(v, numbers.Real) and not isinstance(v, bool) for v in pair
    ):
        raise InputError("obstacle_density", f"must be a number or a (lo, hi) pair, got {value!r}")
    lo, hi = float(pair[0]), float(pair[1])
    if not (0.0 <= lo < 1.0 and 0.0 <= hi < 1.0 and lo <= hi) or math.isnan(lo + hi):
        raise InputError("obstacle_density", f"must lie in [0, 1) (and lo <= hi), got {value!r}")
    return lo, hi


#: Cells drawn per chunk by :meth:`RandomMaps.sample_with_inside` (bounds its float64 scratch).
SAMPLE_CHUNK_CELLS = 1 << 21


def _all_true(rows: torch.Tensor) -> torch.Tensor:
    """``rows.all(dim=1)`` of a contiguous bool ``[n, k]``, read 8 cells at a time when ``k`` allows
    (a row is all True when every int64 word of it is 0x0101010101010101)."""
    n, k = rows.shape
    if k % 8 or not rows.is_contiguous() or rows.device.type != "cpu":
        return rows.all(dim=1)
    return (rows.view(torch.uint8).view(torch.int64) == 0x0101010101010101).view(n, -1).all(dim=1)


MAP_STYLES = ("iid", "rooms", "mixed")


def room_map(height: int, width: int, clutter: float, rng: np.random.Generator,
             min_room: int = 3, max_room: int = 10) -> np.ndarray:
    """A floor plan (bool ``[height, width]``, True = obstacle): the map split recursively into
    rooms by one-cell walls (binary space partition), each wall with one or two doorways, the cells
    on both sides of a doorway kept free, and ``clutter`` (the share of obstacle cells, furniture)
    drawn independently inside the rooms.

    Why (ours): real maps have structure, corridors and rooms that an explorer can learn
    to expect; the independent-cell maps have none, so nothing there rewards a learned prior.
    Rooms are ``min_room``-``max_room`` cells a side, or larger when a split would leave one
    thinner than ``min_room`` (a split stops with probability 1/2 once a region fits ``max_room``)."""
    grid = np.zeros((height, width), dtype=bool)
    doors: list = []
    stack = [(0, 0, height, width)]
    while stack:
        r0, c0, r1, c1 = stack.pop()
        hh, ww = r1 - r0, c1 - c0
        can_h, can_v = hh >= 2 * min_room + 1, ww >= 2 * min_room + 1
        if not (can_h or can_v) or (max(hh, ww) <= max_room and rng.random() < 0.5):
            continue
        horizontal = can_h and (not can_v or hh > ww or (hh == ww and rng.random() < 0.5))
        if horizontal:
            r = int(rng.integers(r0 + min_room, r1 - min_room))
            grid[r, c0:c1] = True
            for _ in range(int(rng.integers(1, 3))):
                doors.append((r, int(rng.integers(c0, c1)), True))
            stack += [(r0, c0, r, c1), (r + 1, c0, r1, c1)]
        else:
            c = int(rng.integers(c0 + min_room, c1 - min_room))
            grid[r0:r1, c] = True
            for _ in range(int(rng.integers(1, 3))):
                doors.append((int(rng.integers(r0, r1)), c, False))
            stack += [(r0, c0, r1, c), (r0, c + 1, r1, c1)]
    if clutter > 0:
        grid |= rng.random((height, width)) < clutter
    for r, c, horizontal in doors:  # the doorway and the cells on both sides of it stay free
        grid[r, c] = False
        for dr, dc in (((-1, 0), (1, 0)) if horizontal else ((0, -1), (0, 1))):
            if 0 <= r + dr < height and 0 <= c + dc < width:
                grid[r + dr, c + dc] = False
    return grid


class RandomMaps:
    """A seeded source of random maps with independent Bernoulli obstacles (or floor plans).

    Each of ``height``, ``width`` and ``obstacle_density`` is a single value or a ``(lo, hi)``
    pair: sizes are then drawn uniformly from the inclusive integer range and the density
    uniformly from ``[lo, hi)``, per map, so one source can give maps of mixed sizes. Maps smaller
    than :attr:`max_shape` sit in the top-left corner and are padded with obstacles. A map whose
    cells all came out as obstacles gets one random cell cleared, so every map has a free cell;
    unreachable pockets are allowed (only the base's component is coverable).

    Args:
        height: map height (rows), an int >= 2 or an inclusive ``(lo, hi)`` range.
        width: map width (columns), an int >= 2 or an inclusive ``(lo, hi)`` range.
        obstacle_density: probability that a cell is an obstacle, in ``[0, 1)``, or a ``(lo, hi)``
            range.
        style: ``iid`` (the default: independent cells), ``rooms`` (floor plans,
            :func:`room_map`, with the drawn density as the clutter inside the rooms) or ``mixed``
            (each map one or the other with probability 1/2). The size and density draws are the
            same for every style, so ``iid`` maps are what they always were.

    Raises:
        InputError: (a ``ValueError``) on a size below 2, a density outside ``[0, 1)``, or a
            reversed range.
    """

    def __init__(
        self,
        height: Union[int, Sequence[int]],
        width: Union[int, Sequence[int]],
        obstacle_density: Union[float, Sequence[float]],
        style: str = "iid",
    ):
        if style not in MAP_STYLES:
            raise InputError("style", f"must be one of {', '.join(MAP_STYLES)}, got {style!r}")
        self.style = style
        self._height_arg, self._width_arg, self._density_arg = height, width, obstacle_density
        self.height_range = _int_range("height", height)
        self.width_range = _int_range("width", width)
        self.density_range = _density_range(obstacle_density)

    @property
    def max_shape(self) -> tuple[int, int]:
        """``(Hmax, Wmax)``: the shape every sampled batch is padded to."""
        return self.height_range[1], self.width_range[1]

    def sample(self, count: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """Draw ``count`` maps (see :meth:`sample_with_inside`, which also returns the in-map masks)."""
        return self.sample_with_inside(count, generator)[0]

    def sample_with_inside(
        self, count: int, generator: Optional[torch.Generator] = None,
        on_chunk: Optional[Callable[[int, int, torch.Tensor], None]] = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``count`` maps and their in-map masks.

        The draws happen in a fixed order (heights, widths, densities, cells, fallback cells), so
        the result depends only on the generator's state and ``count``.

        Args:
            count: number of maps (>= 0).
            generator: the ``torch.Generator`` to draw from; ``None`` uses torch's global one.
            on_chunk: called as ``on_chunk(i, j, maps[i:j])`` once the cells of maps ``i`` to ``j``
                are drawn (the env labels them in other threads while the rest are drawn). Only a
                map that came out all obstacle changes afterwards (one fallback cell freed).

        Returns:
            ``(maps, inside)``: ``torch.BoolTensor [count, Hmax, Wmax]`` each (on the generator's
            device). ``maps`` is ``True`` = obstacle; map ``i`` occupies ``[:h_i, :w_i]`` and the
            rest (padding, ``inside`` False there) is ``True``.
        """
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 0:
            raise ValueError(f"count must be a non-negative int, got {count!r}")
        count = int(count)
        device = generator.device if generator is not None else torch.device("cpu")
        hmax, wmax = self.max_shape
        (hlo, hhi), (wlo, whi), (dlo, dhi) = self.height_range, self.width_range, self.density_range

        heights = torch.randint(hlo, hhi + 1, (count,), generator=generator, device=device)
        widths = torch.randint(wlo, whi + 1, (count,), generator=generator, device=device)
        density = dlo + (dhi - dlo) * torch.rand(
            count, generator=generator, device=device, dtype=torch.float64
        )
        one_size = hlo == hhi == hmax and wlo == whi == wmax
        if one_size:  # every cell is inside
            inside = torch.ones(count, hmax, wmax, dtype=torch.bool, device=device)
        else:
            rows = torch.arange(hmax, device=device)
            cols = torch.arange(wmax, device=device)
            inside = (rows[None, :, None] < heights[:, None, None]) & (
                cols[None, None, :] < widths[:, None, None]
            )
        if self.style != "iid":
            return self._plans(count, generator, heights, widths, density, inside, on_chunk)
        # On the CPU the cells are drawn in chunks of maps and compared at once: the same stream as one
        # big draw, without a float64 array of every cell (0.5 GB at 4096 maps of 128x128).
        maps = torch.empty(count, hmax, wmax, dtype=torch.bool, device=device)
        full = torch.empty(count, dtype=torch.bool, device=device)
        per_map = max(1, hmax * wmax)
        chunk = max(1, SAMPLE_CHUNK_CELLS // per_map) if device.type == "cpu" else max(1, count)
        for i in range(0, count, chunk):
            j = min(count, i + chunk)
            u = torch.rand(j - i, hmax, wmax, generator=generator, device=device, dtype=torch.float64)
            part = maps[i:j]
            torch.lt(u, density[i:j, None, None], out=part)
            if not one_size:
                part |= ~inside[i:j]
            full[i:j] = _all_true(part.view(j - i, -1))
            if on_chunk is not None:
                on_chunk(i, j, part)

        # Fallback cell for each map (drawn for all, used where a map came out all obstacle).
        fallback = torch.rand(count, 2, generator=generator, device=device, dtype=torch.float64)
        fr = (fallback[:, 0] * heights).long().clamp(max=hmax - 1)
        fc = (fallback[:, 1] * widths).long().clamp(max=wmax - 1)
        if bool(full.any()):
            idx = torch.nonzero(full).flatten()
            maps[idx, fr[idx], fc[idx]] = False
        return maps, inside

    def _plans(self, count, generator, heights, widths, density, inside, on_chunk):
        """``rooms`` / ``mixed`` maps: each drawn by numpy from a seed taken off ``generator``."""
        device = inside.device
        hmax, wmax = self.max_shape
        seeds = torch.randint(0, 2 ** 62, (count,), generator=generator, device=device).tolist()
        coin = torch.rand(count, generator=generator, device=device, dtype=torch.float64).tolist()
        maps = np.ones((count, hmax, wmax), dtype=bool)
        for i in range(count):
            h, w, d = int(heights[i]), int(widths[i]), float(density[i])
            rng = np.random.default_rng(seeds[i])
            if self.style == "rooms" or coin[i] < 0.5:
                grid = room_map(h, w, d, rng)
            else:
                grid = rng.random((h, w)) < d
            if grid.all():
                grid[int(rng.integers(h)), int(rng.integers(w))] = False
            maps[i, :h, :w] = grid
        out = torch.from_numpy(maps).to(device)
        if on_chunk is not None:
            on_chunk(0, count, out)
        return out, inside

    def __repr__(self) -> str:
        extra = "" if self.style == "iid" else f", style={self.style!r}"
        return (
            f"RandomMaps(height={self._height_arg!r}, width={self._width_arg!r}, "
            f"obstacle_density={self._density_arg!r}{extra})"
        )


# ----------------------------------------------------------------------------------------------
# Finding maps
# ----------------------------------------------------------------------------------------------


def _ros_image_of(yaml_path: Path) -> Optional[Path]:
    """The image a ROS YAML file names, resolved, or ``None`` if it cannot be told (no error)."""
    try:
        meta = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
        image = Path(meta["image"])
    except Exception:  # a broken YAML is reported by load_map later, not here
        return None
    return (image if image.is_absolute() else yaml_path.parent / image).resolve()


def list_maps(paths: Sequence[PathLike]) -> list[Path]:
    """Expand map files and directories into a list of map files.

    A file is kept as given (its format is checked when it is loaded). A directory gives its
    ``.map``, ``.yaml``, ``.yml``, ``.npy`` and ``.png`` files (not recursively), sorted by name;
    an image that a ROS YAML file in the same directory names is left out, since it is loaded
    through that YAML file.

    Args:
        paths: files and/or directories.

    Returns:
        The map files, in the order given (each directory's files sorted by name).

    Raises:
        InputError: for a path that does not exist, or a directory with no map file.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    found: list[Path] = []
    for item in paths:
        p = Path(item)
        if not p.exists():
            raise InputError(p, "no such file or directory")
        if not p.is_dir():
            found.append(p)
            continue
        files = sorted(
            (f for f in p.iterdir() if f.is_file() and f.suffix.lower() in DIRECTORY_EXTENSIONS),
            key=lambda f: f.name,
        )
        images = {
            img
            for f in files
            if f.suffix.lower() in (".yaml", ".yml")
            for img in [_ros_image_of(f)]
            if img is not None
        }
        files = [f for f in files if f.resolve() not in images]
        if not files:
            raise InputError(
                p, f"directory has no map file ({', '.join(DIRECTORY_EXTENSIONS)})"
            )
        found.extend(files)
    return found


def read_map_source(map_source, batch: int,
                    name: str = "array") -> tuple[Optional["RandomMaps"], Optional[torch.Tensor], str]:
    """What an env's map source is: ``(random_maps, fixed, name)``. A :class:`RandomMaps` gives
    itself, no fixed maps and its ``repr``; a map file (str or path) is loaded (:func:`load_map`) and
    named by its path; an array (``[H, W]`` or ``[batch, H, W]``, truthy = obstacle) is read as bool
    and keeps ``name``. Fixed maps come back as ``[batch, H, W]`` (an ``[H, W]`` map expanded, a
    view).

    Raises:
        InputError: an array of another shape.
    """
    if isinstance(map_source, RandomMaps):
        return map_source, None, repr(map_source)
    if isinstance(map_source, (str, Path)):
        name = str(map_source)
        fixed = torch.as_tensor(load_map(map_source))
    else:
        fixed = torch.as_tensor(np.asarray(map_source)).bool()
    if fixed.dim() == 2:
        fixed = fixed.expand(batch, *fixed.shape)
    if fixed.dim() != 3 or fixed.shape[0] != batch:
        raise InputError(name, f"map array must be [H, W] or [B, H, W] with B = {batch}, got {tuple(fixed.shape)}")
    return None, fixed, name


def map_name(path: PathLike) -> str:
    """A map's display name: its file name without the extension (``maps/lak307d.map`` -> ``lak307d``)."""
    return Path(path).stem


def shipped_map(name: str) -> Path:
    """Path of a map shipped in ``permqn/data/maps/`` (MovingAI benchmark copies).

    Args:
        name: the map's name, with or without ``.map`` (e.g. ``"random-32-32-20"``).

    Raises:
        InputError: if there is no such shipped map (the message lists the available ones).
    """
    stem = name[:-4] if name.lower().endswith(".map") else name
    path = _MAPS_DIR / f"{stem}.map"
    if not path.is_file():
        available = ", ".join(sorted(f.stem for f in _MAPS_DIR.glob("*.map")))
        raise InputError(name, f"no shipped map of that name (available: {available})")
    return path
