"""The README's Python example runs as printed: a shipped model covers a shipped map in a user's loop."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_readme_has_one_python_example():
    assert len(readme_python_blocks()) == 1


def test_readme_python_example_runs_and_covers_the_map(capsys):
    namespace: dict = {}
    exec(compile(readme_python_blocks()[0], "README.md", "exec"), namespace)
    assert namespace["coverage"] == 1.0
    assert namespace["steps"] > 0
    assert "coverage 1.000" in capsys.readouterr().out
