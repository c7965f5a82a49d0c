"""The Dynamic Map Benchmark end to end: a simulated drive in the benchmark's layout,
``dynmap compare --export dmb`` writing one output per method beside gt_cloud.pcd, those
files scored here with the benchmark's rule (re-done from its evaluator) against the numbers
dynmap prints; and the automatic choice of a model without intensity for the benchmark's
PCDs (whose intensity field holds labels)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from dynmap.cli import app
from dynmap.io.pointcloud import read_pcd, write_pcd

runner = CliRunner()
METHODS = ["dynmap", "all-static", "em", "fused", "oracle", "octomap", "dufomap"]
STEMS = {"dynmap": "dynmap", **{k: f"dynmap-{k}" for k in METHODS if k != "dynmap"}}


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """Eight scans of the street (VLP-16: traffic and parked cars) in the benchmark's
    layout."""
    out = tmp_path_factory.mktemp("dmb") / "drive"
    invoke("simulate", "--scene", "street", "--scans", 8, "--seed", 3, "--sensor",
           "vlp16", "--format", "dmb", "--out", out, "--no-pictures")
    return out


def evaluate_like_the_benchmark(folder, stem, threshold=0.05):
    """export_eval_pcd.cpp + evaluate_all.py, re-done: a gt_cloud.pcd point is removed when
    its nearest output point is farther than the threshold; SA, DA, AA, HA [%]."""
    gt, _ = read_pcd(folder / "gt_cloud.pcd")
    out, _ = read_pcd(folder / f"{stem}_output.pcd")
    g = np.stack([gt[c] for c in "xyz"], 1).astype(np.float64)
    o = np.stack([out[c] for c in "xyz"], 1).astype(np.float64)
    dist, _ = cKDTree(o).query(g)
    removed = dist > threshold
    dynamic = gt["intensity"] != 0
    correct_static = np.count_nonzero(~removed & ~dynamic)
    correct_dynamic = np.count_nonzero(removed & dynamic)
    sa = 100.0 * correct_static / np.count_nonzero(~dynamic)
    da = 100.0 * correct_dynamic / np.count_nonzero(dynamic)
    return sa, da, np.sqrt(sa * da), 2 * sa * da / (sa + da)


def printed_table(output, caption_start):
    """{method label: [SA, DA, AA, HA]} of the table printed under the caption."""
    lines = output.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(caption_start))
    rows = {}
    for ln in lines[start + 3:]:
        m = re.match(r"^\s*(.+?)\s+(–|[\d.]+)\s+(–|[\d.]+)\s+(–|[\d.]+)\s+(–|[\d.]+)$", ln)
        if not m:
            break
        rows[m.group(1)] = [None if v == "–" else float(v) for v in m.groups()[1:]]
    return rows


def test_compare_exports_every_method_and_the_benchmark_rule_agrees(drive, tiny_model_noint,
                                                                     tmp_path):
    theirs = drive / "octomap_output.pcd"  # the benchmark's own OctoMap output: untouched
    write_pcd(theirs, np.zeros((3, 3), np.float32), {"intensity": np.zeros(3, np.float32)})
    before = theirs.read_bytes()
    out = tmp_path / "cmp"
    output = invoke("compare", "--data", drive, "--out", out, "--methods", ",".join(METHODS),
                    "--model", tiny_model_noint, "--sensor", "vlp16", "--export", "dmb",
                    "--no-progress")
    m = json.loads((out / "metrics.json").read_text())
    assert theirs.read_bytes() == before
    assert m["dmb_outputs"]["folder"] == str(drive)
    assert set(m["dmb_outputs"]["files"]) == set(METHODS)
    # one file per method beside gt_cloud.pcd, and the benchmark's own one left as it was
    assert sorted(p.name for p in drive.glob("*_output.pcd")) == \
        sorted([f"{STEMS[k]}_output.pcd" for k in METHODS] + [theirs.name])
    gt = read_pcd(drive / "gt_cloud.pcd")[0]
    assert 0 < np.count_nonzero(gt["intensity"]) < len(gt["intensity"])  # both kinds scored
    table = printed_table(output, "Moving objective (the benchmark: only what moved leaves), "
                                  "the benchmark's point rule")
    from dynmap.pipeline.mapping.methods import method_label

    for key in METHODS:
        info = m["dmb_outputs"]["files"][key]
        assert info["path"] == f"{STEMS[key]}_output.pcd"
        fields, _ = read_pcd(drive / info["path"])
        assert list(fields) == ["x", "y", "z", "intensity"]  # PCL PointXYZI
        assert len(fields["x"]) == info["points"] > 0
        want = evaluate_like_the_benchmark(drive, STEMS[key])
        got = m["methods"][key]["objectives"]["moving"]["point_rule"]
        assert got["ground_truth"] == "gt_cloud.pcd" and got["threshold_m"] == 0.05
        assert np.isfinite(want).all()
        np.testing.assert_allclose([got[f] for f in ("SA", "DA", "AA", "HA")], want,
                                   rtol=1e-9)
        np.testing.assert_allclose(table[method_label(key)], np.round(want, 1), atol=0.051)
        # the movable objective is scored from the labels/ sidecar, by both rules
        assert set(m["methods"][key]["objectives"]["movable"]) == {"cell_rule", "point_rule"}
    # the oracle (p = the movable truth) removes the movable points, all-static does not
    movable = {k: m["methods"][k]["objectives"]["movable"]["cell_rule"]["DA"] for k in METHODS}
    assert movable["oracle"] > 95 > 50 > movable["all-static"]
    # removing every movable point (the oracle) loses the parked cars, static under "moving"
    moving = {k: m["methods"][k]["objectives"]["moving"]["point_rule"]["SA"] for k in METHODS}
    assert moving["oracle"] < moving["all-static"] - 1
    assert m["model"] == str(tiny_model_noint) and m["notices"] == []
    report = (out / "report.html").read_text()
    assert report.count('<div class="row">') == 2  # the objectives side by side, per rule


def test_a_second_run_writes_elsewhere_when_told(drive, tiny_model_noint, tmp_path):
    folder = tmp_path / "outputs"
    invoke("map", "--data", drive, "--all-static", "--out", tmp_path / "m", "--sensor",
           "vlp16", "--export", "dmb", "--dmb-out", folder, "--max-scans", 2, "--no-progress")
    m = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert m["dmb_outputs"]["folder"] == str(folder)
    assert (folder / "dynmap-all-static_output.pcd").exists()
    # the benchmark scores all of gt_cloud.pcd: a run on 2 of 8 scans is told so
    assert any("2 of the sequence's scans" in n for n in m["notices"])


@pytest.fixture(scope="module")
def tiny_dmb(tiny_seq, tmp_path_factory):
    """The tiny VLP-16 sequence in the benchmark's layout (no reflectance in its PCDs),
    written by ``dynmap convert``."""
    out = tmp_path_factory.mktemp("tinydmb") / "seq"
    printed = invoke("convert", "--data", tiny_seq, "--out", out)
    assert "scans: 4" in printed and (out / "gt_cloud.pcd").exists()
    assert sorted(p.name for p in (out / "labels").iterdir()) == \
        sorted(p.name.replace(".pcd", ".label") for p in (out / "pcd").iterdir())
    again = runner.invoke(app, ["convert", "--data", str(tiny_seq), "--out", str(out)])
    assert again.exit_code == 1 and "already holds" in again.output  # never overwritten
    return out


def test_model_without_intensity_is_chosen_for_the_benchmark_pcds(tiny_dmb, tiny_seq,
                                                                  tiny_model,
                                                                  tiny_model_noint, tmp_path,
                                                                  monkeypatch):
    import dynmap.model.resolve as resolve

    common = ["--data", tiny_dmb, "--sensor", "vlp16", "--no-progress"]
    # given explicitly
    out = invoke("map", *common, "--model", tiny_model, "--model-without-intensity",
                 tiny_model_noint, "--out", tmp_path / "a")
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["model"] == str(tiny_model_noint) and "carry no intensity" in m["notices"][0]
    assert "carry no intensity" in out
    # none available: refused, naming the scan and the channel, before any map is built
    refused = runner.invoke(app, [str(a) for a in ("map", *common, "--model", tiny_model,
                                                   "--out", tmp_path / "b")])
    assert refused.exit_code == 1 and "000000.pcd" in refused.output
    assert "intensity channel" in refused.output and not (tmp_path / "b" / "maps").exists()
    # ... or, asked for, the model itself fed zeros, with a loud warning in metrics.json
    invoke("map", *common, "--model", tiny_model, "--missing-intensity", "zeros", "--out",
           tmp_path / "z")
    m = json.loads((tmp_path / "z" / "metrics.json").read_text())
    assert m["model"] == str(tiny_model) and m["notices"][0].startswith("WARNING")
    assert "fed zeros" in m["notices"][0]
    # the registry's counterpart of a shipped name, where it is installed
    shipped = tmp_path / "data"
    shipped.mkdir()
    (shipped / "tiny.pt").write_bytes(tiny_model.read_bytes())
    (shipped / "tiny-noint.pt").write_bytes(tiny_model_noint.read_bytes())
    monkeypatch.setattr(resolve, "data_path", lambda name: shipped / name)
    monkeypatch.setitem(resolve.SHIPPED, "tiny", "tiny.pt")
    monkeypatch.setitem(resolve.SHIPPED, "tiny-noint", "tiny-noint.pt")
    monkeypatch.setitem(resolve.WITHOUT_INTENSITY, "tiny", "tiny-noint")
    invoke("map", *common, "--model", "tiny", "--out", tmp_path / "c")
    m = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert m["model"] == "tiny-noint"
    # scans with reflectance keep the model asked for
    from dynmap.io.readers import open_dataset
    from dynmap.pipeline.mapping import make_run_config
    from dynmap.pipeline.mapping.inputs import choose_model

    cfg = make_run_config(data=str(tiny_seq), model="tiny")
    assert choose_model(cfg, open_dataset(tiny_seq)) == ("tiny", [])
    cfg = make_run_config(data=str(tiny_dmb), model="tiny")
    assert choose_model(cfg, open_dataset(tiny_dmb))[0] == "tiny-noint"
