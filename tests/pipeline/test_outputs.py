"""Output folders: a used ``--out`` is refused unless ``--overwrite`` (or ``--resume``), so two
runs never mix; an output path that cannot be written fails in one line before any work."""

from __future__ import annotations

import os

import numpy as np
import pytest
from typer.testing import CliRunner

from dynmap.cli import app
from dynmap.errors import DataError
from dynmap.pipeline.outdir import check_output_file, check_output_folder

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_check_output_folder_rules(tmp_path):
    out = tmp_path / "o"
    assert check_output_folder(out, ("a.txt", "maps")) == out and out.is_dir()
    (out / "a.txt").write_text("x")
    (out / "maps").mkdir()
    (out / "notes.md").write_text("mine")
    with pytest.raises(DataError, match=r"already holds results \(a.txt, maps\).*--overwrite"):
        check_output_folder(out, ("a.txt", "maps"))
    check_output_folder(out, ("a.txt", "maps"), resume=True)  # continuing: all stays
    assert (out / "a.txt").exists()
    check_output_folder(out, ("a.txt", "maps"), overwrite=True)
    assert not (out / "a.txt").exists() and not (out / "maps").exists()
    assert (out / "notes.md").read_text() == "mine"  # not ours: left alone
    (tmp_path / "f").write_text("")
    with pytest.raises(DataError, match="exists and is not a folder"):
        check_output_folder(tmp_path / "f", ())
    with pytest.raises(DataError, match="is a file, not a folder"):
        check_output_file(tmp_path / "f" / "x.onnx")
    with pytest.raises(DataError, match="is a folder"):
        check_output_file(out)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs a user that file permissions apply to")
def test_unwritable_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(DataError, match="cannot"):
            check_output_folder(ro / "x", ())
    finally:
        ro.chmod(0o755)


COMMANDS = {
    "map": ["map", "--data", "{seq}", "--all-static", "--sensor", "vlp16"],
    "compare": ["compare", "--data", "{seq}", "--methods", "all-static", "--sensor", "vlp16"],
    "run": ["run", "--data", "{seq}", "--model", "{model}", "--sensor", "vlp16"],
    "predict": ["predict", "--model", "{model}", "--data", "{seq}", "--no-png"],
    "evaluate": ["evaluate", "--model", "{model}", "--data", "{seq}", "--figures", "0"],
}


def _args(name, tiny_seq, tiny_model, out, *extra):
    return [a.format(seq=tiny_seq, model=tiny_model) for a in COMMANDS[name]] + [
        "--out", str(out), "--no-progress", *extra]


@pytest.mark.parametrize("name", list(COMMANDS))
def test_used_out_is_refused_unless_overwrite(name, tiny_seq, tiny_model, tmp_path):
    out = tmp_path / name
    first = _run(*_args(name, tiny_seq, tiny_model, out))
    assert first.exit_code == 0, first.output
    if name == "evaluate":  # everything it writes is what --overwrite replaces
        from dynmap.pipeline.outdir import EVALUATE_OUTPUTS

        assert {p.name for p in out.iterdir()} <= set(EVALUATE_OUTPUTS)
    # a file of an earlier, longer run
    stale = out / ("figures" if name == "evaluate" else "probabilities") / "999999.npy"
    stale.parent.mkdir(exist_ok=True)
    np.save(stale, np.zeros(3))
    again = _run(*_args(name, tiny_seq, tiny_model, out))
    assert again.exit_code == 1
    assert "already holds results" in again.output and "--overwrite" in again.output
    assert "Traceback" not in again.output
    replaced = _run(*_args(name, tiny_seq, tiny_model, out, "--overwrite"))
    assert replaced.exit_code == 0, replaced.output
    assert not stale.exists()  # nothing of the earlier run is mixed in


@pytest.mark.parametrize("name", list(COMMANDS))
def test_out_that_is_a_file_fails_before_any_work(name, tiny_seq, tiny_model, tmp_path,
                                                  no_work):
    target = tmp_path / "file"
    target.write_text("")
    result = _run(*_args(name, tiny_seq, tiny_model, target))
    assert result.exit_code == 1, result.output
    assert result.output.strip().splitlines()[-1] == \
        f"error: {target}: output folder exists and is not a folder"


@pytest.mark.parametrize("args", [
    ["train", "--data", "{seq}", "--epochs", "1"],
    ["project"],
    ["simulate", "--scans", "1"],
    ["export", "--model", "light"],
    ["calibrate", "--model", "{model}", "--data", "{seq}"],
])
def test_other_commands_with_an_unusable_out(args, tiny_seq, tiny_model, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = {"export": blocker / "x.onnx", "calibrate": blocker / "c.pt"}.get(args[0], blocker)
    result = _run(*[a.format(seq=tiny_seq, model=tiny_model) for a in args], "--out", out)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and str(blocker) in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_resume_and_overwrite_rules(tiny_seq, tmp_path):
    out = tmp_path / "m"
    args = _args("map", tiny_seq, None, out)
    nothing = _run(*args, "--resume")
    assert nothing.exit_code == 1 and "nothing to resume" in nothing.output
    assert _run(*args).exit_code == 0
    both = _run(*args, "--resume", "--overwrite")
    assert both.exit_code == 1 and "give one" in both.output


def test_api_snippet_style_second_run(tmp_path):
    """run_maps itself (the Python entry point) follows the same rule."""
    import tiny_lidar
    from dynmap.pipeline.mapping import make_run_config, run_maps

    seq = tiny_lidar.write_semantickitti(tmp_path / "00", 2, seed=8)
    cfg = make_run_config(data=str(seq), methods=["all-static"], sensor="vlp16")
    run_maps(cfg, tmp_path / "r", progress=False)
    with pytest.raises(DataError, match="already holds results"):
        run_maps(cfg, tmp_path / "r", progress=False)
    run_maps(cfg, tmp_path / "r", progress=False, overwrite=True)
