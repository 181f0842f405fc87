"""Map files as they are found (no ``type`` line, any header order, trailing blanks, CRLF, no final
newline), coarsening to robot-sized cells, the memory guard, and a fuzz test: a bad file only
ever gives :class:`InputError`."""

from __future__ import annotations

import io
import random

import numpy as np
import pytest
from PIL import Image

from permqn.common import maps
from permqn.common.errors import InputError
from permqn.common.maps import coarsen, load_map

ROWS = [".@..", "@..T", "S.W."]
EXPECTED = [[False, True, False, False], [True, False, False, True], [True, False, True, False]]


@pytest.mark.parametrize("text", [
    "height 3\nwidth 4\nmap\n" + "\n".join(ROWS) + "\n",                       # no type line
    "width 4\nheight 3\ntype octile\nmap\n" + "\n".join(ROWS),                 # any order, no final newline
    "type octile  \nheight 3\t\nwidth 4 \nmap \n" + "  \n".join(ROWS) + "  \n",  # trailing blanks
    "height 3\r\nwidth 4\r\nmap\r\n" + "\r\n".join(ROWS) + "\r\n",             # CRLF, no type
    "TYPE octile\nHEIGHT 3\nWIDTH 4\nMAP\n" + "\n".join(ROWS) + "\n\n\n",      # upper case, blank tail
])
def test_movingai_as_found(tmp_path, text):
    path = tmp_path / "found.map"
    path.write_bytes(text.encode())
    assert load_map(path).tolist() == EXPECTED


def test_coarsen_cell_free_only_if_all_pixels_free():
    g = np.zeros((5, 5), bool)
    g[0, 0] = True
    out = coarsen(g, 2)
    # 3x3: top-left block has an obstacle; the right and bottom blocks are partial (padded = obstacle)
    assert out.tolist() == [[True, False, True], [False, False, True], [True, True, True]]
    assert coarsen(g, 1).tolist() == g.tolist()


def _ros_map(tmp_path, resolution=0.05, size=384):
    """A turtlebot3-like ROS map: 384x384 pixels at 5 cm, a free 2 m x 3 m room (walls 10 cm) in
    the middle of unknown border (ROS 205 = unknown, 254 = free, 0 = occupied)."""
    img = np.full((size, size), 205, np.uint8)
    r0, c0 = 150, 140  # the room: 40 x 60 pixels of free space inside a 2-pixel wall
    img[r0 - 2:r0 + 42, c0 - 2:c0 + 62] = 0
    img[r0:r0 + 40, c0:c0 + 60] = 254
    Image.fromarray(img).save(tmp_path / "tb3.pgm")
    (tmp_path / "tb3.yaml").write_text(f"image: tb3.pgm\nresolution: {resolution}\norigin: [-10, -10, 0]\n"
                                       "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return tmp_path / "tb3.yaml"


def test_ros_cell_size_in_metres(tmp_path):
    path = _ros_map(tmp_path)
    fine = load_map(path)
    assert fine.shape == (384, 384) and int((~fine).sum()) == 40 * 60
    coarse = load_map(path, cell_size=0.2)  # 4 pixels of 5 cm per cell
    assert coarse.shape == (96, 96)
    # free blocks lie wholly inside rows 150..189 and columns 140..199: row blocks 38..46 (9),
    # column blocks 35..49 (15)
    assert int((~coarse).sum()) == 9 * 15
    free_blocks = ~fine.reshape(96, 4, 96, 4).any(axis=(1, 3))
    assert np.array_equal(~coarse, free_blocks)
    with pytest.raises(InputError, match="whole number of pixels"):
        load_map(path, cell_size=0.07)


def test_cell_size_pixels_for_other_formats(tmp_path):
    g = np.zeros((6, 6), bool)
    g[5, 5] = True
    np.save(tmp_path / "g.npy", g)
    assert load_map(tmp_path / "g.npy", cell_size=3).tolist() == [[False, False], [False, True]]
    with pytest.raises(InputError, match="whole number"):
        load_map(tmp_path / "g.npy", cell_size=1.5)


def test_memory_guard_gives_the_estimate():
    assert maps.estimate_env_bytes(100, 200, 4) == maps.BYTES_PER_CELL * 100 * 200 * 4
    assert maps.check_memory(10, 10, 2, limit_gb=1.0) == maps.BYTES_PER_CELL * 200
    with pytest.raises(InputError) as info:
        maps.check_memory(32768, 32768, 64, limit_gb=1.0, source="big.map")
    msg = str(info.value)
    assert msg.startswith("big.map: needs about 2048.0 GiB for a 32768x32768 map x 64 envs")
    assert "limit of 1.0 GiB" in msg
    total = maps.machine_memory_bytes()
    if total is not None:  # default limit: half the machine
        with pytest.raises(InputError, match="50% of this machine's memory"):
            maps.check_memory(32768, 32768, 10 * (total // (maps.BYTES_PER_CELL * 32768 ** 2) + 1))


def test_npy_too_large_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.npy"
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(1, 40000))
    del arr
    with pytest.raises(InputError, match="exceeds 32768 cells per side"):
        load_map(path)


# ----------------------------------------------------------------------------------------------
# Fuzz: random bytes and mutated headers only ever give InputError
# ----------------------------------------------------------------------------------------------

GOOD_MAP = ("type octile\nheight 3\nwidth 4\nmap\n" + "\n".join(ROWS) + "\n").encode()
GOOD_PGM = b"P5\n4 3\n255\n" + bytes([0, 254, 254, 0, 254, 205, 0, 254, 254, 254, 254, 0])
GOOD_YAML = b"image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


def _npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array([[0, 1, 0], [1, 0, 0]], dtype=np.uint8))
    return buf.getvalue()


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.array([[0, 255], [255, 0]], np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _mutate(data: bytes, rng: random.Random) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(5)
        i = rng.randrange(len(data) + 1)
        if op == 0 and data:  # flip a byte
            data[min(i, len(data) - 1)] = rng.randrange(256)
        elif op == 1:  # insert random bytes
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 2:  # cut
            del data[i:i + rng.randint(1, 16)]
        elif op == 3:  # truncate
            del data[i:]
        else:  # swap in a header-ish token
            tok = rng.choice([b"height", b"width", b"type", b"map", b"99999", b"-1", b"0", b"\r\n", b"\n",
                              b"P5", b"P2", b"65535", b":", b"image:", b"[", b"nan", b"1e309"])
            data[i:i] = tok
    return bytes(data)


CASES = [("m.map", GOOD_MAP, "m.map"), ("m.pgm", GOOD_PGM, "m.yaml"), ("m.yaml", GOOD_YAML, "m.yaml"),
         ("m.npy", _npy(), "m.npy"), ("m.png", _png(), "m.png"), ("m.pgm", GOOD_PGM, "m.pgm")]


@pytest.mark.parametrize("name,good,target", CASES, ids=[f"{n}->{t}" for n, _, t in CASES])
def test_fuzz_only_input_error(tmp_path, name, good, target):
    rng = random.Random(f"{name}{target}")
    (tmp_path / "m.yaml").write_bytes(GOOD_YAML)
    (tmp_path / "m.pgm").write_bytes(GOOD_PGM)
    for i in range(150):
        data = _mutate(good, rng) if i % 5 else bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))
        (tmp_path / name).write_bytes(data)
        try:
            grid = load_map(tmp_path / target)
        except InputError as err:
            assert "\n" not in str(err)
            continue
        assert grid.dtype == bool and grid.ndim == 2 and grid.size > 0


def test_cell_size_reaches_training_and_make_env(tmp_path):
    from permqn.learners.tabular import training_map
    from permqn.common.config import load_config
    from permqn.envs.coverage import make_env

    img = np.full((40, 48), 254, np.uint8)  # 2 m x 2.4 m free at 5 cm, one obstacle pixel
    img[0, 0] = 0
    Image.fromarray(img).save(tmp_path / "room.png")
    (tmp_path / "room.yaml").write_text("image: room.png\nresolution: 0.05\norigin: [0, 0, 0]\n"
                                        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    cfg = load_config(None, [f"env.map={tmp_path / 'room.yaml'}", "env.cell_size=0.2", "env.start=[5, 5]"])
    grid, start, _ = training_map(cfg)
    assert grid.shape == (10, 12) and grid[0, 0] and int(grid.sum()) == 1 and start == (5, 5)
    env = make_env(cfg.env, cfg.reward, batch_size=2)
    assert tuple(env.true_map.shape) == (2, 10, 12)
    cfg = load_config(None, [f"env.map={tmp_path / 'room.yaml'}", "env.memory_limit_gb=0.000000001"])
    with pytest.raises(InputError, match="needs about"):
        make_env(cfg.env, cfg.reward, batch_size=2)
