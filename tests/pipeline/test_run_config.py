"""The mapping commands' options against the configuration fields, ``--config FILE`` of
map / compare / run / train, the method registry, and the typed results record."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer.main
import yaml
from typer.testing import CliRunner

import dynmap.cli.train  # noqa: F401  (registers the command)
from dynmap.cli import app
from dynmap.cli.mapping import CONFIG_OPTIONS, RUN_ONLY_OPTIONS, _field
from dynmap.cli.train import NON_CONFIG_OPTIONS, RUN_OPTIONS, TRAINING_OPTIONS
from dynmap.io.mapfiles import load_map
from dynmap.mapping.config import MapConfig
from dynmap.model.training import TrainConfig
from dynmap.pipeline.mapping import METHODS, REGISTRY, MapRunConfig, RunResults, make_run_config
from dynmap.pipeline.mapping.methods import build_methods
from dynmap.pipeline.train import TrainRunConfig

runner = CliRunner()
#: options of the mapping commands that choose what is built or where it goes
COMMAND_OPTIONS = {"out", "data", "model", "probabilities", "all_static", "em", "oracle",
                   "methods", "baselines"}


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def _params(name):
    return {p.name: p for p in typer.main.get_command(app).commands[name].params}


@pytest.mark.parametrize("command", ["map", "compare", "run"])
def test_mapping_options_are_the_config_fields(command):
    params = _params(command)
    for name in params:
        assert name in CONFIG_OPTIONS or name in RUN_ONLY_OPTIONS or name in COMMAND_OPTIONS \
            or name == "ctx", \
            f"{command} --{name} is neither a config field nor a declared run option"
    for name, (_, path, _) in CONFIG_OPTIONS.items():
        field = _field(path)  # raises KeyError for a field that does not exist
        assert name in params, name
        if name != "export":  # the comma-separated form of the exports list
            assert params[name].default == field.default, name
            assert field.description and field.description in params[name].help, name
    assert set(MapRunConfig.model_fields) >= {p for _, p, _ in CONFIG_OPTIONS.values()
                                              if "." not in p}
    assert {p.split(".")[1] for _, p, _ in CONFIG_OPTIONS.values() if "." in p} <= \
        set(MapConfig.model_fields)


def test_train_options_are_the_config_fields():
    params = _params("train")
    for name in params:
        assert name in TRAINING_OPTIONS or name in RUN_OPTIONS or name in NON_CONFIG_OPTIONS, \
            name
    assert set(TRAINING_OPTIONS.values()) <= set(TrainConfig.model_fields)
    assert set(RUN_OPTIONS.values()) <= set(TrainRunConfig.model_fields)


def test_config_file_reruns_a_map_and_takes_overrides(tiny_seq, tmp_path):
    first = tmp_path / "first"
    invoke("map", "--data", tiny_seq, "--all-static", "--out", first, "--sensor", "vlp16",
           "--voxel-size", "0.5", "--stride", "2", "--no-progress")
    again = tmp_path / "again"
    invoke("map", "--config", first / "config.yaml", "--out", again, "--no-progress")
    assert yaml.safe_load((again / "config.yaml").read_text()) == \
        yaml.safe_load((first / "config.yaml").read_text())
    a = load_map(first / "maps" / "all-static.npz").to_cells()
    b = load_map(again / "maps" / "all-static.npz").to_cells()
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.beta, b.beta)
    other = tmp_path / "other"
    invoke("compare", "--config", first / "config.yaml", "--out", other, "--methods",
           "all-static,oracle", "--max-scans", "1", "--no-progress")
    cfg = yaml.safe_load((other / "config.yaml").read_text())
    assert cfg["methods"] == ["all-static", "oracle"] and cfg["max_scans"] == 1
    assert cfg["mapping"]["voxel_size"] == 0.5 and cfg["stride"] == 2  # kept from the file
    assert json.loads((other / "metrics.json").read_text())["scans"] == 1
    bad = runner.invoke(app, ["run", "--config", str(tmp_path / "none.yaml"), "--out",
                              str(tmp_path / "x")])
    assert bad.exit_code == 1 and "does not exist" in bad.output
    missing = runner.invoke(app, ["run", "--out", str(tmp_path / "y")])
    assert missing.exit_code == 1 and "--data" in missing.output


def test_config_file_of_a_training_run(tiny_seq, tmp_path):
    base = ["--sensor", "vlp16", "--channels", "rangediff,intensity", "--model-arg",
            "widths=[8,8,16,16]", "--threads", "1", "--no-progress", "--origin-shifts", "1",
            "--augment-per-image", "1", "--max-scans", "2", "--val-split", "0"]
    invoke("train", "--data", tiny_seq, "--out", tmp_path / "a", "--epochs", "1", *base)
    invoke("train", "--config", tmp_path / "a" / "config.yaml", "--out", tmp_path / "b",
           "--lr", "0.002", "--no-progress")
    a = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    b = yaml.safe_load((tmp_path / "b" / "config.yaml").read_text())
    assert b["training"]["lr"] == 0.002
    b["training"]["lr"] = a["training"]["lr"]
    assert a == b


def test_methods_are_registry_keys():
    assert METHODS == ("dynmap", "all-static", "em", "fused", "oracle", "paper",
                       "paper-static", "octomap", "dufomap")
    assert all(REGISTRY[k].key == k for k in METHODS)
    cfg = make_run_config(data=".", methods=["octomap", "em", "dynmap"])
    methods = build_methods(cfg)
    keys = methods.keys + list(methods.skipped)
    assert keys[:2] == ["em", "dynmap"] and "octomap" in keys  # peers after the grid methods
    assert methods.main() == "em"  # the first method with a grid map of its own
    assert set(methods.grids()) == {"all-static", "dynmap"}  # EM reads the all-static grid
    # fused reads the dynmap grid too: it is built for it, with the dynmap method's settings
    fused = build_methods(make_run_config(data=".", methods=["fused"]))
    grids = fused.grids()
    assert set(grids) == {"all-static", "dynmap"} and grids["dynmap"][1].key == "dynmap"
    assert grids["dynmap"][0].track_probability and fused.sharing("dynmap") == ["fused"]
    assert fused.needs_p and fused.main() == "fused"
    with pytest.raises(ValueError, match="unknown method"):
        MapRunConfig(data=".", methods=["slam"])


def test_results_are_typed_and_read_back(tiny_seq, tmp_path):
    out = tmp_path / "m"
    invoke("map", "--data", tiny_seq, "--em", "--out", out, "--sensor", "vlp16",
           "--no-progress")
    raw = json.loads((out / "metrics.json").read_text())
    results = RunResults.read(out)
    assert results.metrics() == raw  # metrics.json is exactly the record
    assert results.methods["em"].iterations == raw["methods"]["em"]["iterations"] >= 1
    assert results.main_method == "em" and results.SA == raw["SA"]
    assert "stream_scans_per_second" in raw and "ray" not in raw  # only what was measured
    rows = results.comparison_rows()
    assert [r["key"] for r in rows] == ["em"] and rows[0]["method"] == "EM (Hähnel et al.)"
    with pytest.raises(ValueError):
        RunResults.model_validate({**raw, "typo": 1})


# ----------------------------------------------------------------------------- one source of truth


def test_the_preset_is_the_mapping_unless_given():
    from dynmap.mapping.config import map_config

    assert MapRunConfig(data=".", preset="paper").mapping == map_config("paper")
    assert MapRunConfig(data=".").mapping == map_config("dynmap")
    cfg = MapRunConfig(data=".", preset="paper", mapping=map_config("paper", voxel_size=0.5))
    assert cfg.preset_overrides() == {"voxel_size": 0.5}
    assert cfg.describe_preset() == "paper with voxel_size 0.5"
    assert MapRunConfig(data=".", preset="paper").describe_preset() == "paper"


@pytest.mark.parametrize(("field", "value"), [
    ("methods", ["dynmapp"]), ("format", "kitty"), ("backend", "onyx"), ("preset", "papr"),
    ("sensor", "hdl65"), ("ordered", "maybe"), ("missing_intensity", "ignore"),
    ("threads", 0)])
def test_settings_are_typed(field, value):
    from pydantic import ValidationError

    with pytest.raises(ValidationError) as e:
        MapRunConfig(data=".", **{field: value})
    assert e.value.errors()[0]["loc"] == (field,)  # the error names the setting


def test_config_yaml_says_what_ran(tiny_seq, tmp_path):
    """The paper preset maps with the paper's update (a Python caller gives no mapping), and
    config.yaml records the mean-p tracking the dynmap/oracle grids ran with (Fig. 4)."""
    import yaml

    from dynmap.io.mapfiles import load_map
    from dynmap.mapping.config import map_config
    from dynmap.pipeline.mapping import run_maps

    cfg = MapRunConfig(data=str(tiny_seq), preset="paper", methods=["all-static", "oracle"],
                       sensor="vlp16")
    run_maps(cfg, tmp_path / "a", progress=False)
    written = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    assert written["preset"] == "paper"
    assert written["mapping"] == map_config("paper").model_dump(mode="json")
    ran = {name: load_map(tmp_path / "a" / "maps" / f"{name}.npz").config
           for name in ("all-static", "oracle")}
    assert not ran["all-static"].hit_precedence and ran["all-static"].surface_margin == 0
    assert written["mean_probability_maps"] is True
    assert ran["oracle"].track_probability and not ran["all-static"].track_probability
    off = cfg.model_copy(update={"mean_probability_maps": False})
    run_maps(off, tmp_path / "b", progress=False)
    assert not load_map(tmp_path / "b" / "maps" / "oracle.npz").config.track_probability
    assert yaml.safe_load((tmp_path / "b" / "config.yaml").read_text())[
        "mean_probability_maps"] is False


@pytest.mark.parametrize("segments", [True, False])
def test_the_map_runs_predictor_averages_over_segments_unless_told_not_to(
        segments, tiny_seq, tiny_model, tmp_path):
    from dynmap.pipeline.mapping.inputs import open_inputs

    cfg = MapRunConfig(data=str(tiny_seq), model=str(tiny_model), sensor="vlp16",
                       backend="torch", segments=segments)
    inputs = open_inputs(cfg, tmp_path)
    assert (inputs.predictor.segments is not None) is segments
