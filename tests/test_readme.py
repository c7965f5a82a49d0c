"""The README's Python example runs as written (in a temporary folder)."""

from __future__ import annotations

import os
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    match = re.search(r"<!-- api-example -->\s*```python\n(.*?)```", text, re.S)
    assert match, "README has no <!-- api-example --> python block"
    return match.group(1)


def test_readme_api_example_runs(tmp_path, capsys):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 15  # "a ten-line example", give or take imports
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for _ in range(2):  # a user runs it again in the same folder
            exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
            out = capsys.readouterr().out
            assert "dynamic" in out and (tmp_path / "static_map.ply").exists()
    finally:
        os.chdir(cwd)


def test_demo_end_to_end_on_a_short_drive(tmp_path):
    """The README's first command, shortened: the demo's whole path on 6 scans."""
    from typer.testing import CliRunner

    from dynmap.cli import app

    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--scans", "6",
                                      "--no-progress"])
    assert result.exit_code == 0, result.output
    for name in ("report.md", "report.html", "metrics.json", "comparison.md",
                 "static_map.ply", "pictures/fig5_dynamic_removal_movable.png",
                 "pictures/fig4_mean_probability.png"):
        assert (tmp_path / name).exists(), name
    assert "dynmap (predicted p)" in result.output and "OctoMap" in result.output
