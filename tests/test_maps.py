"""Tests for permqn.common.maps: file formats, validation, connectivity and random maps."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from permqn.common.errors import InputError
from permqn.common.maps import (
    RandomMaps,
    coverable_mask,
    largest_component,
    list_maps,
    load_map,
    map_name,
    pick_start,
    shipped_map,
    validate_map,
)

T, F = True, False

# ----------------------------------------------------------------------------------------------
# Shipped maps
# ----------------------------------------------------------------------------------------------

# (height, width, free cells). The free counts were taken from the files with a shell
# (`tail -n +5 FILE | fold -w1 | sort | uniq -c`, counting '.'), not with permqn.
SHIPPED = {
    "empty-32-32": (32, 32, 1024),
    "empty-64-64": (64, 64, 4096),
    "random-32-32-10": (32, 32, 922),
    "random-32-32-20": (32, 32, 819),
    "random-64-64-20": (64, 64, 3270),
    "lak307d": (84, 84, 4706),
    "Berlin_1_256": (256, 256, 47540),
}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_map_parses(name):
    path = shipped_map(name)
    lines = path.read_text().splitlines()
    # Header read straight from the text: "type octile", "height H", "width W", "map".
    assert lines[0].split() == ["type", "octile"]
    height = int(lines[1].split()[1])
    width = int(lines[2].split()[1])
    assert lines[3].strip() == "map"
    assert (height, width) == SHIPPED[name][:2]

    grid = load_map(path)
    assert grid.dtype == bool
    assert grid.shape == (height, width)
    assert int((~grid).sum()) == SHIPPED[name][2]

    rows = lines[4 : 4 + height]
    rng = np.random.default_rng(0)
    cells = [(0, 0), (height - 1, width - 1), (0, width - 1), (height - 1, 0)]
    cells += [tuple(int(v) for v in rng.integers((height, width))) for _ in range(40)]
    for r, c in cells:
        assert grid[r, c] == (rows[r][c] not in ".G"), (name, r, c, rows[r][c])


def test_shipped_map_spot_cells_by_hand():
    # random-32-32-20.map, map row 0 is "@@...@..@........@............@." (from the file):
    # columns 0, 1, 5, 8 are '@', column 2 is '.'.
    grid = load_map(shipped_map("random-32-32-20"))
    row0 = shipped_map("random-32-32-20").read_text().splitlines()[4]
    assert grid[0].tolist() == [ch != "." for ch in row0]
    # lak307d has 569 'T' (tree) cells, all of which must be obstacles.
    text = shipped_map("lak307d").read_text().splitlines()[4:]
    trees = [(r, c) for r, row in enumerate(text) for c, ch in enumerate(row) if ch == "T"]
    assert len(trees) == 569
    lak = load_map(shipped_map("lak307d"))
    assert all(lak[r, c] for r, c in trees)


def test_shipped_map_name_forms():
    assert shipped_map("lak307d") == shipped_map("lak307d.map")
    assert shipped_map("lak307d").name == "lak307d.map"
    with pytest.raises(InputError, match="no shipped map.*available: .*lak307d"):
        shipped_map("no-such-map")


def test_map_name():
    assert map_name("some/dir/lak307d.map") == "lak307d"
    assert map_name(Path("x/office.yaml")) == "office"


# ----------------------------------------------------------------------------------------------
# MovingAI .map
# ----------------------------------------------------------------------------------------------

TINY_ROWS = [".@G.", "T..O", "S.W."]
# '.' and 'G' free, '@ O T S W' obstacle, cell by cell:
TINY_EXPECTED = [
    [F, T, F, F],
    [T, F, F, T],
    [T, F, T, F],
]


def test_tiny_movingai_cell_by_cell(tmp_path):
    path = tmp_path / "tiny.map"
    path.write_text("type octile\nheight 3\nwidth 4\nmap\n" + "\n".join(TINY_ROWS) + "\n")
    grid = load_map(path)
    assert grid.dtype == bool and grid.shape == (3, 4)
    assert grid.tolist() == TINY_EXPECTED


def test_movingai_tolerated_variants(tmp_path):
    # Windows line endings, width before height, no final newline, trailing blank lines.
    crlf = tmp_path / "crlf.map"
    crlf.write_bytes(("type octile\r\nwidth 4\r\nheight 3\r\nmap\r\n" + "\r\n".join(TINY_ROWS)).encode())
    assert load_map(crlf).tolist() == TINY_EXPECTED
    blank = tmp_path / "blank.MAP"
    blank.write_text("type octile\nheight 3\nwidth 4\nmap\n" + "\n".join(TINY_ROWS) + "\n\n\n")
    assert load_map(blank).tolist() == TINY_EXPECTED


# ----------------------------------------------------------------------------------------------
# ROS map_server yaml + pgm/png
# ----------------------------------------------------------------------------------------------

# Pixel values (8-bit) and thresholds occupied 0.65, free 0.196 (the ROS defaults).
ROS_VALUES = np.array([[0, 254, 205, 30], [100, 80, 220, 50]])
# negate 0: p = (255 - v) / 255
#   0 -> 1.000 obst | 254 -> 0.0039 free | 205 -> 0.19608 unknown | 30 -> 0.882 obst
#   100 -> 0.608 unknown | 80 -> 0.686 obst | 220 -> 0.137 free | 50 -> 0.804 obst
# unknown (free_thresh <= p <= occupied_thresh) counts as an obstacle.
ROS_EXPECTED_NEGATE0 = [[T, F, T, T], [T, T, F, T]]
# negate 1: p = v / 255
#   0 -> 0 free | 254 -> 0.996 obst | 205 -> 0.804 obst | 30 -> 0.118 free
#   100 -> 0.392 unknown | 80 -> 0.314 unknown | 220 -> 0.863 obst | 50 -> 0.19608 unknown
ROS_EXPECTED_NEGATE1 = [[F, T, T, F], [T, T, T, T]]


def write_pgm(path: Path, values: np.ndarray, kind: str, maxval: int = 255) -> None:
    """Write a PGM by hand (P5 binary or P2 plain), with a header comment."""
    h, w = values.shape
    header = f"{kind}\n# written by test_maps\n{w} {h}\n{maxval}\n".encode()
    if kind == "P5":
        dtype = ">u2" if maxval > 255 else np.uint8
        body = values.astype(dtype).tobytes()
    else:
        body = "\n".join(" ".join(str(int(v)) for v in row) for row in values).encode() + b"\n"
    path.write_bytes(header + body)


def write_ros_yaml(path: Path, image: str, negate: int = 0, extra: str = "") -> None:
    path.write_text(
        f"image: {image}\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\n"
        f"negate: {negate}\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}"
    )


@pytest.mark.parametrize("kind", ["P5", "P2"])
@pytest.mark.parametrize(
    "negate, expected", [(0, ROS_EXPECTED_NEGATE0), (1, ROS_EXPECTED_NEGATE1)]
)
def test_ros_pgm_cell_by_cell(tmp_path, kind, negate, expected):
    write_pgm(tmp_path / "room.pgm", ROS_VALUES, kind)
    write_ros_yaml(tmp_path / "room.yaml", "room.pgm", negate)
    grid = load_map(tmp_path / "room.yaml")
    assert grid.dtype == bool
    assert grid.tolist() == expected


def test_ros_pgm_16bit_and_subdirectory(tmp_path):
    # 16-bit P5: v16 = v * 257 gives p = (65535 - 257 v) / 65535 = (255 - v) / 255, as for 8-bit.
    (tmp_path / "img").mkdir()
    write_pgm(tmp_path / "img" / "deep.pgm", ROS_VALUES * 257, "P5", maxval=65535)
    write_ros_yaml(tmp_path / "deep.yml", "img/deep.pgm", 0, extra="mode: trinary\n")
    assert load_map(tmp_path / "deep.yml").tolist() == ROS_EXPECTED_NEGATE0


def test_ros_png_image(tmp_path):
    Image.fromarray(ROS_VALUES.astype(np.uint8), mode="L").save(tmp_path / "room.png")
    write_ros_yaml(tmp_path / "room.yaml", "room.png", 0)
    assert load_map(tmp_path / "room.yaml").tolist() == ROS_EXPECTED_NEGATE0


# ----------------------------------------------------------------------------------------------
# .npy and .png
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "array",
    [
        np.array([[True, False, False], [False, True, True]]),
        np.array([[1, 0, 0], [0, 1, 1]], dtype=np.uint8),
        np.array([[1, 0, 0], [0, 1, 1]], dtype=np.int64),
        # nonzero = obstacle, whatever the value
        np.array([[2.5, 0.0, 0.0], [0.0, -1.0, 1.0]]),
    ],
    ids=["bool", "uint8", "int64", "float"],
)
def test_npy_round_trip(tmp_path, array):
    np.save(tmp_path / "grid.npy", array)
    grid = load_map(tmp_path / "grid.npy")
    assert grid.dtype == bool
    assert grid.tolist() == [[T, F, F], [F, T, T]]


def test_png_gray_round_trip(tmp_path):
    # dark (< 128) = obstacle: 0 and 127 are obstacles, 128 and 255 free.
    values = np.array([[0, 127, 128, 255], [255, 128, 127, 0]], dtype=np.uint8)
    Image.fromarray(values, mode="L").save(tmp_path / "g.png")
    assert load_map(tmp_path / "g.png").tolist() == [[T, T, F, F], [F, F, T, T]]
    # An obstacle grid written as black/white comes back unchanged.
    grid = np.random.default_rng(1).random((7, 9)) < 0.3
    Image.fromarray(np.where(grid, 0, 255).astype(np.uint8)).save(tmp_path / "bw.png")
    assert np.array_equal(load_map(tmp_path / "bw.png"), grid)


def test_png_colour_is_channel_mean(tmp_path):
    # (255, 0, 255): mean 170 -> free (its luma 0.299*255 + 0.114*255 = 105 would be dark);
    # (0, 255, 0): mean 85 -> obstacle (its luma 0.587*255 = 150 would be light).
    rgb = np.array([[[255, 0, 255], [0, 255, 0]]], dtype=np.uint8)
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "c.png")
    assert load_map(tmp_path / "c.png").tolist() == [[F, T]]


def test_bare_pgm(tmp_path):
    write_pgm(tmp_path / "bare.pgm", np.array([[0, 127, 128, 255]]), "P2")
    assert load_map(tmp_path / "bare.pgm").tolist() == [[T, T, F, F]]


# ----------------------------------------------------------------------------------------------
# Malformed input -> InputError naming the file
# ----------------------------------------------------------------------------------------------


def _npy_bytes(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


H = "type octile\nheight 2\nwidth 3\nmap\n"
GOOD_PGM = b"P5\n2 2\n255\n\x00\x10\x20\x30"
YAML_OK_TAIL = "occupied_thresh: 0.65\nfree_thresh: 0.196\nnegate: 0\n"

# (id, files to write {name: bytes or str}, file to load, expected fragment of the problem)
MALFORMED = [
    ("map-empty", {"e.map": ""}, "e.map", "empty file"),
    ("map-no-header", {"n.map": "...\n...\n"}, "n.map", "malformed header line 1"),
    ("map-type", {"t.map": H.replace("octile", "grid") + "...\n...\n"}, "t.map", "unsupported map type"),
    ("map-no-width", {"w.map": "type octile\nheight 2\nmap\n...\n...\n"}, "w.map", "no 'width'"),
    ("map-height-text", {"h.map": H.replace("height 2", "height two") + "...\n...\n"}, "h.map", "height must be an integer"),
    ("map-height-zero", {"z.map": H.replace("height 2", "height 0")}, "z.map", "height must be an integer"),
    ("map-duplicate", {"d.map": "type octile\nheight 2\nheight 2\nwidth 3\nmap\n"}, "d.map", "duplicate 'height'"),
    ("map-no-map-line", {"m.map": "type octile\nheight 2\nwidth 3\n"}, "m.map", "no 'map' line"),
    ("map-few-rows", {"f.map": H + "...\n"}, "f.map", "height 2 but the map has 1 rows"),
    ("map-many-rows", {"g.map": H + "...\n...\n...\n"}, "g.map", "height 2 but the map has 3 rows"),
    ("map-short-row", {"s.map": H + "...\n..\n"}, "s.map", "map row 1 (line 6) has 2 characters"),
    ("map-long-row", {"l.map": H + "....\n...\n"}, "l.map", "map row 0 (line 5) has 4 characters"),
    ("map-bad-char", {"b.map": H + "...\n..x\n"}, "b.map", "unknown character 'x' at row 1, column 2"),
    ("map-space", {"sp.map": H + "...\n. .\n"}, "sp.map", "unknown character ' ' at row 1, column 1"),
    ("map-binary", {"bin.map": b"\xff\xfe\x00\x01"}, "bin.map", "not a text file"),
    ("yaml-syntax", {"y.yaml": "image: [unclosed\n"}, "y.yaml", "invalid YAML"),
    ("yaml-not-mapping", {"l.yaml": "- a\n- b\n"}, "l.yaml", "expected a YAML mapping"),
    ("yaml-unknown-key", {"u.yaml": "image: a.pgm\noccupied_tresh: 0.65\nfree_thresh: 0.2\n"}, "u.yaml", "unknown key 'occupied_tresh'"),
    ("yaml-no-image", {"i.yaml": YAML_OK_TAIL}, "i.yaml", "missing key 'image'"),
    ("yaml-no-thresh", {"t.yaml": "image: a.pgm\nfree_thresh: 0.2\n"}, "t.yaml", "missing key 'occupied_thresh'"),
    ("yaml-thresh-text", {"x.yaml": "image: a.pgm\noccupied_thresh: high\nfree_thresh: 0.2\n", "a.pgm": GOOD_PGM}, "x.yaml", "'occupied_thresh' must be a number"),
    ("yaml-thresh-range", {"r.yaml": "image: a.pgm\noccupied_thresh: 1.5\nfree_thresh: 0.2\n", "a.pgm": GOOD_PGM}, "r.yaml", "must be a number in [0, 1]"),
    ("yaml-thresh-order", {"o.yaml": "image: a.pgm\noccupied_thresh: 0.3\nfree_thresh: 0.6\n", "a.pgm": GOOD_PGM}, "o.yaml", "must not exceed 'occupied_thresh'"),
    ("yaml-negate", {"n.yaml": "image: a.pgm\noccupied_thresh: 0.65\nfree_thresh: 0.2\nnegate: 2\n", "a.pgm": GOOD_PGM}, "n.yaml", "'negate' must be 0 or 1"),
    ("yaml-mode-raw", {"m.yaml": "image: a.pgm\nmode: raw\n" + YAML_OK_TAIL, "a.pgm": GOOD_PGM}, "m.yaml", "unsupported 'mode'"),
    ("yaml-image-type", {"it.yaml": "image: 3\n" + YAML_OK_TAIL}, "it.yaml", "'image' must be a file name"),
    ("yaml-image-missing", {"im.yaml": "image: nope.pgm\n" + YAML_OK_TAIL}, "im.yaml", "image 'nope.pgm' not found"),
    ("pgm-bad-header", {"bh.yaml": "image: bh.pgm\n" + YAML_OK_TAIL, "bh.pgm": b"P5\n2 x\n255\n\x00"}, "bh.yaml", "image 'bh.pgm': malformed PGM header"),
    ("pgm-not-pgm", {"np.yaml": "image: np.pgm\n" + YAML_OK_TAIL, "np.pgm": b"hello"}, "np.yaml", "not a PGM file"),
    ("pgm-colour", {"p6.yaml": "image: p6.pgm\n" + YAML_OK_TAIL, "p6.pgm": b"P6\n1 1\n255\n\x00\x00\x00"}, "p6.yaml", "only grayscale PGM"),
    ("pgm-truncated", {"tr.yaml": "image: tr.pgm\n" + YAML_OK_TAIL, "tr.pgm": b"P5\n2 2\n255\n\x00\x10"}, "tr.yaml", "truncated PGM data (2 of 4 bytes)"),
    ("pgm-header-truncated", {"th.yaml": "image: th.pgm\n" + YAML_OK_TAIL, "th.pgm": b"P5\n2 2\n"}, "th.yaml", "truncated PGM header"),
    ("pgm-p2-count", {"pc.yaml": "image: pc.pgm\n" + YAML_OK_TAIL, "pc.pgm": b"P2\n2 2\n255\n0 1 2\n"}, "pc.yaml", "expected 4 PGM samples, found 3"),
    ("pgm-p2-text", {"pt.yaml": "image: pt.pgm\n" + YAML_OK_TAIL, "pt.pgm": b"P2\n2 1\n255\n0 z\n"}, "pt.yaml", "non-integer PGM sample"),
    ("pgm-above-maxval", {"pm.yaml": "image: pm.pgm\n" + YAML_OK_TAIL, "pm.pgm": b"P2\n2 1\n15\n0 16\n"}, "pm.yaml", "above maxval 15"),
    ("yaml-png-garbage", {"pg.yaml": "image: pg.png\n" + YAML_OK_TAIL, "pg.png": b"not a png"}, "pg.yaml", "image 'pg.png': not a readable image"),
    ("npy-3d", {"a.npy": _npy_bytes(np.zeros((2, 2, 2), bool))}, "a.npy", "expected a 2-D array, got shape (2, 2, 2)"),
    ("npy-1d", {"b.npy": _npy_bytes(np.zeros(4, bool))}, "b.npy", "expected a 2-D array"),
    ("npy-empty", {"c.npy": _npy_bytes(np.zeros((0, 3), bool))}, "c.npy", "empty"),
    ("npy-strings", {"d.npy": _npy_bytes(np.array([["a", "b"]]))}, "d.npy", "unsupported array dtype"),
    ("npy-nan", {"e.npy": _npy_bytes(np.array([[0.0, np.nan]]))}, "e.npy", "NaN"),
    ("npy-object", {"f.npy": _npy_bytes(np.array([[None, 1]], dtype=object))}, "f.npy", "not a readable .npy"),
    ("npy-garbage", {"g.npy": b"garbage"}, "g.npy", "not a readable .npy"),
    ("png-garbage", {"h.png": b"\x89PNG broken"}, "h.png", "not a readable image"),
    ("unknown-extension", {"grid.txt": "..."}, "grid.txt", "unknown map extension '.txt'"),
    ("missing-file", {}, "absent.map", "no such file"),
]


@pytest.mark.parametrize(
    "files, target, fragment", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_input_raises_input_error(tmp_path, files, target, fragment):
    for name, content in files.items():
        data = content.encode() if isinstance(content, str) else content
        (tmp_path / name).write_bytes(data)
    with pytest.raises(InputError) as info:
        load_map(tmp_path / target)
    message = str(info.value)
    assert target in message
    assert info.value.source == str(tmp_path / target)
    assert fragment in info.value.problem, message
    assert "\n" not in message


def test_directory_is_not_a_map(tmp_path):
    (tmp_path / "dir.map").mkdir()
    with pytest.raises(InputError, match="dir.map: is a directory"):
        load_map(tmp_path / "dir.map")


# ----------------------------------------------------------------------------------------------
# Validation and components
# ----------------------------------------------------------------------------------------------

# 4x5 grid ('#' obstacle). 4-connected free components:
#   A = {(0,0), (0,1), (1,0)}                      size 3
#   B = {(0,3), (0,4), (1,3), (1,4), (2,3)}         size 5   <- largest
#   C = {(2,1), (3,0), (3,1), (3,2)}               size 4
#   D = {(3,4)}                                    size 1
# A-C touch only diagonally at (1,0)-(2,1) and B-D at (2,3)-(3,4): 8-connectivity would
# give A+C = 7 as the largest, so the test tells the two apart.
GRID_TEXT = [
    "..#..",
    ".##..",
    "#.#.#",
    "...#.",
]
GRID = np.array([[ch == "#" for ch in row] for row in GRID_TEXT])
COMP_A = {(0, 0), (0, 1), (1, 0)}
COMP_B = {(0, 3), (0, 4), (1, 3), (1, 4), (2, 3)}
COMP_C = {(2, 1), (3, 0), (3, 1), (3, 2)}
COMP_D = {(3, 4)}


def cells(mask: np.ndarray) -> set:
    return {(int(r), int(c)) for r, c in np.argwhere(mask)}


def test_largest_component_is_4_connected():
    mask = largest_component(GRID)
    assert mask.dtype == bool and mask.shape == GRID.shape
    assert cells(mask) == COMP_B


@pytest.mark.parametrize(
    "base, expected",
    [((0, 0), COMP_A), ((1, 0), COMP_A), ((2, 3), COMP_B), ((3, 0), COMP_C), ((3, 4), COMP_D)],
)
def test_coverable_mask(base, expected):
    assert cells(coverable_mask(GRID, base)) == expected


@pytest.mark.parametrize("base", [(0, 2), (4, 0), (0, -1)])
def test_coverable_mask_rejects_bad_base(base):
    with pytest.raises(ValueError):
        coverable_mask(GRID, base)


def test_largest_component_tie_and_empty():
    # Two components of 2 cells each: the one met first in row-major order wins.
    tie = np.array([[T, T, F], [F, T, F], [F, T, T]])
    # components: {(0,2), (1,2)} (first cell (0,2)) and {(1,0), (2,0)} (first cell (1,0))
    assert cells(largest_component(tie)) == {(0, 2), (1, 2)}
    full = np.ones((3, 3), dtype=bool)
    assert not largest_component(full).any()
    with pytest.raises(ValueError):
        pick_start(full, np.random.default_rng(0))


def test_pick_start_uniform_on_largest_component():
    rng = np.random.default_rng(123)
    draws = [pick_start(GRID, rng) for _ in range(5000)]
    assert all(isinstance(r, int) and isinstance(c, int) for r, c in draws)
    assert set(draws) == COMP_B
    # uniform over 5 cells: 1000 each, sd = sqrt(5000 * 0.2 * 0.8) = 28; allow 5 sd
    counts = {cell: draws.count(cell) for cell in COMP_B}
    assert all(abs(n - 1000) < 140 for n in counts.values()), counts
    # reproducible for a seed
    rng2 = np.random.default_rng(123)
    assert [pick_start(GRID, rng2) for _ in range(10)] == draws[:10]


def test_validate_map():
    validate_map(GRID, "g.map")
    validate_map(GRID, "g.map", start=(3, 4))
    validate_map(GRID, "g.map", start=(np.int64(0), np.int64(0)))
    with pytest.raises(InputError, match=r"^g\.map: no free cell$"):
        validate_map(np.ones((2, 2), dtype=bool), "g.map")
    with pytest.raises(InputError, match=r"^g\.map: start \(0, 2\) is on an obstacle$"):
        validate_map(GRID, "g.map", start=(0, 2))
    with pytest.raises(InputError, match=r"start \(4, 0\) is out of bounds for a 4x5 map"):
        validate_map(GRID, "g.map", start=(4, 0))
    with pytest.raises(InputError, match=r"start \(0, -1\) is out of bounds"):
        validate_map(GRID, "g.map", start=(0, -1))
    with pytest.raises(InputError, match="start must be two integers"):
        validate_map(GRID, "g.map", start=(1.5, 0))
    with pytest.raises(InputError, match="start must be two integers"):
        validate_map(GRID, "g.map", start=(1, 2, 3))


# ----------------------------------------------------------------------------------------------
# RandomMaps
# ----------------------------------------------------------------------------------------------


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_random_maps_reproducible():
    source = RandomMaps((8, 16), (8, 16), (0.1, 0.4))
    a = source.sample(6, gen(7))
    b = source.sample(6, gen(7))
    c = source.sample(6, gen(8))
    assert a.dtype == torch.bool and a.shape == (6, 16, 16)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # the generator advances: two draws in a row differ
    g = gen(7)
    assert not torch.equal(source.sample(6, g), source.sample(6, g))


@pytest.mark.parametrize("density", [0.0, 0.2, 0.5])
def test_random_maps_density(density):
    maps = RandomMaps(64, 64, density).sample(8, gen(0))
    assert maps.shape == (8, 64, 64)
    frac = maps.double().mean().item()
    # 8 * 4096 = 32768 Bernoulli cells: sd = sqrt(p (1 - p) / 32768) <= 0.0028; allow 0.012
    assert abs(frac - density) < 0.012, frac
    if density == 0.0:
        assert not maps.any()


def test_random_maps_density_range():
    maps = RandomMaps(64, 64, (0.1, 0.3)).sample(40, gen(3))
    per_map = maps.double().mean(dim=(1, 2))
    # each map's density is drawn in [0.1, 0.3); 4096 cells: sd <= 0.0072, allow 0.03
    assert per_map.min().item() > 0.1 - 0.03
    assert per_map.max().item() < 0.3 + 0.03
    assert per_map.max().item() - per_map.min().item() > 0.1  # the densities really vary


def test_random_maps_mixed_size_padding():
    source = RandomMaps((3, 10), [4, 12], 0.0)
    assert source.max_shape == (10, 12)
    maps = source.sample(200, gen(5))
    assert maps.shape == (200, 10, 12)
    heights, widths = set(), set()
    for m in maps:
        # density 0: the map itself is all free, so its size is its free block
        free = ~m
        h = int(free.any(dim=1).sum())
        w = int(free.any(dim=0).sum())
        assert 3 <= h <= 10 and 4 <= w <= 12
        assert not m[:h, :w].any()  # top-left block free
        assert m[h:, :].all() and m[:, w:].all()  # padding is obstacle
        heights.add(h)
        widths.add(w)
    # inclusive ranges, every size seen in 200 draws
    assert heights == set(range(3, 11))
    assert widths == set(range(4, 13))


def test_random_maps_always_has_a_free_cell():
    # density 0.999 on 2x2: almost every map comes out all obstacle and gets one cell cleared
    maps = RandomMaps(2, 2, 0.999).sample(100, gen(1))
    free_per_map = (~maps).sum(dim=(1, 2))
    assert (free_per_map >= 1).all()
    assert (free_per_map == 1).sum() > 90
    assert len({tuple(torch.nonzero(~m)[0].tolist()) for m in maps}) == 4  # the cleared cell varies


def test_random_maps_zero_count_and_repr():
    source = RandomMaps(5, (4, 6), [0.1, 0.2])
    assert source.sample(0, gen(0)).shape == (0, 5, 6)
    assert repr(source) == "RandomMaps(height=5, width=(4, 6), obstacle_density=[0.1, 0.2])"


@pytest.mark.parametrize(
    "height, width, density",
    [
        (1, 5, 0.2),
        (5, (6, 3), 0.2),
        (5, (1, 3), 0.2),
        (5, 5, 1.0),
        (5, 5, -0.1),
        (5, 5, (0.3, 0.1)),
        (5, 5, (0.1, 1.0)),
        ("5", 5, 0.2),
        (5.0, 5, 0.2),
        (True, 5, 0.2),
        ((2, 3, 4), 5, 0.2),
        (5, 5, "0.2"),
        (5, 5, float("nan")),
    ],
)
def test_random_maps_rejects_bad_arguments(height, width, density):
    with pytest.raises(ValueError):
        RandomMaps(height, width, density)


def test_random_maps_bad_count():
    with pytest.raises(ValueError):
        RandomMaps(4, 4, 0.2).sample(-1, gen(0))


# ----------------------------------------------------------------------------------------------
# list_maps
# ----------------------------------------------------------------------------------------------


def test_list_maps(tmp_path):
    d = tmp_path / "maps"
    d.mkdir()
    (d / "b.map").write_text("type octile\nheight 1\nwidth 1\nmap\n.\n")
    (d / "a.npy").write_bytes(_npy_bytes(np.zeros((2, 2), bool)))
    write_pgm(d / "room.pgm", ROS_VALUES, "P5")
    write_ros_yaml(d / "room.yaml", "room.pgm")
    Image.fromarray(ROS_VALUES.astype(np.uint8)).save(d / "office.png")
    write_ros_yaml(d / "office.yaml", "office.png")  # office.png is its image: not listed alone
    Image.fromarray(ROS_VALUES.astype(np.uint8)).save(d / "plain.png")
    (d / "notes.txt").write_text("not a map")
    (d / "sub").mkdir()
    (d / "sub" / "deep.map").write_text("ignored: not recursive")

    listed = list_maps([str(d)])
    assert [p.name for p in listed] == ["a.npy", "b.map", "office.yaml", "plain.png", "room.yaml"]
    for p in listed:
        load_map(p)  # every listed file loads

    single = d / "b.map"
    assert list_maps([single, d / "a.npy"]) == [single, d / "a.npy"]

    with pytest.raises(InputError, match="missing.map: no such file or directory"):
        list_maps([single, tmp_path / "missing.map"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: directory has no map file"):
        list_maps([tmp_path / "empty"])


# ---- floor plans (RandomMaps style rooms / mixed) -----------------------------------------------

def test_room_map_walls_doorways_and_connectivity():
    """Without clutter a floor plan has straight one-cell walls, every doorway's two sides are free,
    and all free cells form one component (every room is reachable)."""
    from scipy import ndimage

    from permqn.common.maps import room_map

    for seed in range(20):
        grid = room_map(30, 40, 0.0, np.random.default_rng(seed))
        assert grid.shape == (30, 40) and grid.dtype == bool
        assert 0 < grid.mean() < 0.3  # walls, but mostly rooms
        labels, n = ndimage.label(~grid)
        assert n == 1, f"seed {seed}: {n} components"
        # no 2x2 block of wall cells: walls are one cell thick
        blocks = grid[:-1, :-1] & grid[1:, :-1] & grid[:-1, 1:] & grid[1:, 1:]
        assert not blocks.any()


def test_room_map_clutter_and_small_maps():
    from permqn.common.maps import room_map

    plain = room_map(40, 40, 0.0, np.random.default_rng(1))
    cluttered = room_map(40, 40, 0.2, np.random.default_rng(1))
    assert cluttered.sum() > plain.sum() + 100  # about 0.2 of the rooms' cells more
    assert not room_map(5, 5, 0.0, np.random.default_rng(0)).any()  # too small to split: one room


@pytest.mark.parametrize("style", ["rooms", "mixed"])
def test_styled_random_maps_reproducible_padded_and_free(style):
    src = RandomMaps((10, 30), (12, 36), (0.0, 0.2), style=style)
    a, ia = src.sample_with_inside(16, torch.Generator().manual_seed(3))
    b, ib = src.sample_with_inside(16, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and torch.equal(ia, ib)
    assert a.shape == (16, 30, 36)
    assert bool(a[~ia].all())  # padding is obstacle
    assert bool((~a & ia).flatten(1).any(1).all())  # every map has a free cell
    assert "style=" in repr(src)


def test_iid_style_is_the_old_stream_and_mixed_has_both():
    import hashlib

    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    maps, inside = RandomMaps((10, 20), (10, 20), (0.0, 0.3), style="iid").sample_with_inside(8, g())
    # the digest of the same draw before styles existed (commit e6ac27f)
    digest = hashlib.sha1(maps.numpy().tobytes() + inside.numpy().tobytes()).hexdigest()
    assert digest == "d1b51a9958607d6e95ed098bf1d24406513fad37"
    mixed = RandomMaps(24, 24, 0.0, style="mixed").sample(32, g())
    # at density 0 an iid map is all free; a floor plan has walls
    walled = mixed.flatten(1).any(1)
    assert 0 < int(walled.sum()) < 32


def test_bad_style_is_an_input_error():
    from permqn.common.errors import InputError

    with pytest.raises(InputError, match="style"):
        RandomMaps(8, 8, 0.1, style="caves")


@pytest.mark.slow
def test_env_draws_floor_plans_from_config():
    from permqn.common.config import load_config
    from permqn.envs.coverage import make_env

    cfg = load_config(None, ["env.map_style=rooms", "env.random_height=[20, 24]", "env.random_width=[20, 24]",
                             "env.obstacle_density=0.0", "env.batch_size=4"])
    env = make_env(cfg.env, cfg.reward, seed=0)
    env.reset()
    assert env.random_maps.style == "rooms"
    assert bool((env.world.obstacle & env.world.inside).flatten(1).any(1).all())  # walls inside every map
