"""`dynmap calibrate` end to end: the fitted temperature is folded into a loadable model."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import dynmap.cli.calibrate  # noqa: F401  (registers the command)
from dynmap.cli.app import app
from dynmap.model.checkpoint import load_checkpoint
from dynmap.model.temperature import scaled_p
from dynmap.pipeline.calibrate import held_out_points


def test_calibrate_writes_a_model_whose_p_is_the_scaled_p(tiny_model, tiny_seq, tmp_path):
    out = tmp_path / "calibrated.pt"
    frames = tmp_path / "frames.txt"
    frames.write_text("000002\n000003\n")
    r = CliRunner().invoke(app, ["calibrate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--frames", str(frames), "--out", str(out),
                                 "--threads", "1"])
    assert r.exit_code == 0, r.output
    rec = json.loads(out.with_suffix(".json").read_text())
    assert rec["frames"] == ["000002", "000003"] and rec["nll_after"] <= rec["nll_before"]
    _, meta = load_checkpoint(out)
    assert meta["temperature"] == pytest.approx(rec["temperature"])
    p0, y = held_out_points(tiny_model, tiny_seq, ["000002", "000003"], threads=1)
    p1, y1 = held_out_points(out, tiny_seq, ["000002", "000003"], threads=1)
    assert np.array_equal(y, y1) and np.array_equal(np.isnan(p0), np.isnan(p1))
    ok = np.isfinite(p0) & (p0 > 1e-4) & (p0 < 1 - 1e-4)  # float32 logits: tails imprecise
    np.testing.assert_allclose(p1[ok], scaled_p(p0[ok], rec["temperature"]), atol=2e-4)
    bad = CliRunner().invoke(app, ["calibrate", "--model", str(tiny_model), "--data",
                                   str(tiny_seq), "--out", str(tiny_model)])
    assert bad.exit_code == 1 and "differ" in bad.output
