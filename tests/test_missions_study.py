"""scripts/missions_study.py classical --keep-rows: the kept rows come back as they were written."""

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def study():
    spec = importlib.util.spec_from_file_location("missions_study", ROOT / "scripts/missions_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_read_classical_parses_the_shipped_table(study):
    t = study.read_classical(ROOT / "docs/research/missions-classical.md")
    assert t["command"].startswith("python scripts/missions_study.py classical")
    assert t["maps"] == t["map_names"] == study.DEFAULT_MAPS and (t["episodes"], t["seed"]) == (2, 0)
    assert all(res["cells"] is not None and len(res["cells"]) == len(t["maps"]) for _, _, res in t["rows"])
    pols = [pol for _, pol, _ in t["rows"]]
    assert "frontier + safe return" in pols and "cnn-mission" in pols
    assert all(0 <= res["aggregate"]["coverage"] <= 1 for _, _, res in t["rows"])


def test_keep_rows_with_nothing_rerun_rewrites_the_same_table(study, tmp_path, monkeypatch):
    md = tmp_path / "missions-classical.md"
    shutil.copy(ROOT / "docs/research/missions-classical.md", md)
    monkeypatch.setattr(study, "CLASSICAL_MD", md)
    study.main(["classical", "--policies", "--keep-rows"])
    before = (ROOT / "docs/research/missions-classical.md").read_text().splitlines()
    after = md.read_text().splitlines()
    assert len(before) == len(after) and (tmp_path / "missions-classical.png").exists()
    assert [a for i, a in enumerate(after) if i != 2] == [b for i, b in enumerate(before) if i != 2]
    assert "kept from the earlier full run" in after[2]
    with pytest.raises(SystemExit, match="rerun it whole"):
        study.main(["classical", "--policies", "--keep-rows", "--episodes", "1"])


def test_walks_home_marks_where_each_uninterrupted_walk_home_began(study):
    # out to 3, home (turned at step 3), out to 2 and home again (turned at step 8); no arrival, no mark
    assert study.walks_home([0, 1, 2, 3, 2, 1, 0, 1, 2, 1, 0]) == [3, 8]
    assert study.walks_home([0, 1, 2, 3, 4]) == []
