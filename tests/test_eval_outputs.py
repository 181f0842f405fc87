"""eval.py: argument checks (one-line errors, exit 2, nothing written), the GIF of --animate, the
cropped --plot, --cell-size and the complete aggregate."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script
from PIL import Image

from permqn.common.errors import InputError
from permqn.evaluation.metrics import METRICS

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from permqn.cli import eval as eval_cli  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("random_args,expected", [
    (["8", "8", "1.5", "4"], "error: --random: DENSITY must lie in [0, 1), got 1.5"),
    (["8", "8", "0.2", "0"], "error: --random: COUNT must be at least 1, got 0"),
])
def test_cli_bad_random_exit_2(tmp_path, random_args, expected):
    out = tmp_path / "out.json"
    rc, _, stderr = run_script("permqn.cli.eval", ["--policy", "frontier", "--random", *random_args, "--json", str(out)],
                               cwd=tmp_path)
    assert rc == 2 and stderr.strip() == expected and not out.exists()


@pytest.mark.parametrize("argv,fragment", [
    (["--random", "1", "8", "0.2", "1"], "--random: H and W must be at least 2"),
    (["--random", "8", "8", "0.2", "1", "--episodes", "0"], "--episodes: must be at least 1"),
    (["--random", "8", "8", "0.2", "1", "--cell-size", "0"], "--cell-size: must be positive"),
    (["--random", "8", "8", "0.2", "1", "--memory-limit-gb", "1e-9"], "needs about"),
    (["--random", "8", "8", "0.2", "1", "--start", "-1", "0"], "--start: must be two integers >= 0"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, argv, fragment):
    out = tmp_path / "out.json"
    with pytest.raises(InputError) as info:
        eval_cli.main(["--policy", "frontier", *argv, "--json", str(out)])
    assert fragment in str(info.value) and "\n" not in str(info.value)
    assert not out.exists()


def test_animate_plot_and_cell_size(tmp_path):
    grid = np.zeros((16, 20), bool)  # an open room inside unknown/obstacle border
    grid[:4], grid[-4:], grid[:, :4], grid[:, -4:] = True, True, True, True
    np.save(tmp_path / "room.npy", grid)
    out, plots, gifs = tmp_path / "o.json", tmp_path / "plots", tmp_path / "gifs"
    eval_cli.main(["--policy", "frontier", "--maps", str(tmp_path / "room.npy"), "--episodes", "2",
                   "--cell-size", "2", "--json", str(out), "--plot", str(plots), "--animate", str(gifs)])
    res = json.loads(out.read_text())
    assert res["per_map"][0]["n_free"] == 4 * 6  # 8x12 free pixels -> 4x6 cells of 2x2
    for k in METRICS:
        assert {k, f"{k}_std", f"{k}_count"} <= set(res["aggregate"]) and f"{k}_count" in res["per_map"][0]
    assert res["aggregate"]["coverage_count"] == 2
    gif = Image.open(gifs / "room.gif")
    # one frame per step (Pillow merges identical consecutive frames, e.g. of a bump)
    assert 10 <= gif.n_frames <= 300
    first = np.asarray(gif.convert("RGB"))
    gif.seek(gif.n_frames - 1)
    last = np.asarray(gif.convert("RGB"))
    grey = lambda img: int((img == (150, 150, 150)).all(-1).sum())  # noqa: E731  unknown cells
    assert grey(last) < grey(first)  # the known map grew
    # cropped to the coverable 4x6 cells + a margin of 1: 6 x 8 cells, aspect 6:8
    w, h = gif.size
    assert w / h == pytest.approx(8 / 6)
    assert (plots / "room.png").is_file()


def test_plot_is_cropped_to_the_coverable_area():
    from permqn.planners import make_baseline
    from permqn.evaluation.episodes import evaluate_maps

    grid = np.ones((30, 40), bool)  # mostly unknown border (obstacle), a free 5x7 room at (10, 20)
    grid[10:15, 20:27] = False
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "ros_like.npy", grid)
        _, figures = evaluate_maps(lambda env: make_baseline("frontier", env, seed=0),
                                   [Path(tmp) / "ros_like.npy"], episodes=1, seed=0, plot_dir=Path(tmp),
                                   env_kwargs=dict(obs_crop=3, obs_scales=(1,), obs_global=False))
    ax = figures["ros_like"].axes[0]
    assert ax.get_xlim() == pytest.approx((19 - 0.5, 28 - 0.5))  # columns 19..27: room +- 1
    assert ax.get_ylim() == pytest.approx((16 - 0.5, 9 - 0.5))   # rows 9..15, drawn top-down
