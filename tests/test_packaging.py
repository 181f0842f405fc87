"""The package installs whole: a built wheel carries every subpackage, the console commands, the
shipped configs (``configs/`` as ``permqn/data/configs``), models and maps, and the licence; the
shipped names resolve (``--config dqn``, ``--policy cnn-default``) and paths pass through."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from permqn.common import names
from permqn.common.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    """``[tool.setuptools] packages`` is an explicit list: a new layer folder must be added to it."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(pyproject["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "permqn").rglob("__init__.py")}
    assert found <= listed, f"missing from pyproject's packages: {sorted(found - listed)}"
    assert {"permqn.data.maps", "permqn.data.models", "permqn.data.configs"} <= listed
    assert pyproject["tool"]["setuptools"]["package-dir"] == {"permqn.data.configs": "configs"}
    assert pyproject["project"]["scripts"] == {"permqn-train": "permqn.cli.train:run",
                                               "permqn-eval": "permqn.cli.eval:run"}
    assert "MIT License" in (ROOT / "LICENSE").read_text() and pyproject["project"]["license"] == "MIT"


def test_shipped_names_resolve_and_paths_pass_through(tmp_path):
    assert names.config_path("dqn") == names.config_dir() / "dqn.yaml" and names.config_path("dqn").is_file()
    assert names.model_path("cnn-default") == names.MODEL_DIR / "cnn-default.pt"
    assert names.model_path("cnn-default").is_file()
    assert {"dqn", "tabular-plus", "tabular"} <= set(names.config_names())
    assert {"cnn-default", "window-es", "cnn-dqn"} <= set(names.model_names())
    for given in ("configs/dqn.yaml", "my.yaml", str(tmp_path / "x.yaml"), "some/dir/model"):
        assert names.config_path(given) == Path(given)
    for given in ("runs/x/checkpoint.pt", "model.pt", str(tmp_path / "m.pt")):
        assert names.model_path(given) == Path(given)
    (tmp_path / "local").write_text("")  # an existing file is a path even without a suffix or a slash
    assert names.model_path(tmp_path / "local") == tmp_path / "local"


def test_unknown_names_list_the_shipped_ones():
    with pytest.raises(InputError) as err:
        names.config_path("no-such-config")
    assert err.value.source == "--config" and all(n in err.value.problem for n in names.config_names())
    with pytest.raises(InputError) as err:
        names.model_path("no-such-model", "dqn.init_from")
    assert err.value.source == "dqn.init_from" and all(n in err.value.problem for n in names.model_names())


def test_retraining_never_writes_a_shipped_model(tmp_path):
    with pytest.raises(InputError, match="shipped model's place"):
        names.check_not_shipped(names.MODEL_DIR / "cnn-default.pt")
    assert names.check_not_shipped(tmp_path / "cnn-default.pt") == tmp_path / "cnn-default.pt"
    note = names.trained_model_note(tmp_path / "new.pt")
    assert f"permqn-eval --policy {tmp_path / 'new.pt'}" in note and "cp " in note and "--policy new" in note
    for script in sorted((ROOT / "scripts").glob("train_*")):
        text = script.read_text()
        assert "checkpoints/" not in text and '"checkpoints"' not in text, script.name
        for line in text.splitlines():  # a default output is never among the shipped models
            if "OUT=${" in line or "OUTDIR=${" in line or '"--out"' in line:
                assert "data/models" not in line, (script.name, line)


def _shipped_files() -> set[str]:
    data = ROOT / "permqn" / "data"
    out = {f"permqn/data/configs/{p.name}" for p in (ROOT / "configs").glob("*.yaml")}
    out |= {f"permqn/data/models/{p.name}" for p in (data / "models").glob("*.pt")}
    out |= {f"permqn/data/maps/{p.name}" for p in (data / "maps").glob("*.map")} | {"permqn/data/maps/README.md"}
    return out


@pytest.mark.slow
def test_built_wheel_contains_the_whole_package(tmp_path):
    """``pip wheel --no-deps`` of a copy of the tree (so no stale ``build/`` can leak into it)."""
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", "runs", "plots"))
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                          "-w", str(tmp_path / "wheel"), str(src)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    (wheel,) = (tmp_path / "wheel").glob("permqn-*.whl")
    with zipfile.ZipFile(wheel) as z:
        files = set(z.namelist())
        info = next(n.split("/")[0] for n in files if n.endswith(".dist-info/METADATA"))
        entry_points = z.read(f"{info}/entry_points.txt").decode()
        metadata = z.read(f"{info}/METADATA").decode()
    assert "permqn-train = permqn.cli.train:run" in entry_points
    assert "permqn-eval = permqn.cli.eval:run" in entry_points
    missing = _shipped_files() - files
    assert not missing, f"not in the wheel: {sorted(missing)}"
    modules = {str(p.relative_to(ROOT)) for p in (ROOT / "permqn").rglob("*.py")}
    assert not modules - files, f"modules not in the wheel: {sorted(modules - files)}"
    assert f"{info}/licenses/LICENSE" in files and "License-Expression: MIT" in metadata
    assert not any(n.startswith(("tests/", "configs/", "bench/", "scripts/")) for n in files)
    # what the default run needs is installed by default; Ray and Gymnasium stay extras
    requires = [line for line in metadata.splitlines() if line.startswith("Requires-Dist:")]
    assert all("extra ==" in line for line in requires if any(x in line for x in ("ray", "gymnasium", "pytest")))
