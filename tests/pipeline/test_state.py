"""Checkpoints of a run's state: parts with what changed, replayed bit for bit."""

from __future__ import annotations

import json
import shutil

import numpy as np

from dynmap.pipeline.mapping import RunState, make_run_config
from dynmap.pipeline.mapping.methods import build_methods


def _scan(rng, x: float):
    origin = np.array([x, 0.0, 1.7])
    pts = origin + rng.normal(0, 6, (400, 3))
    # labels of the two objectives differ, so that their ground truths differ
    truth = {"movable": rng.integers(0, 3, 400), "moving": rng.integers(0, 2, 400)}
    return origin, pts, rng.uniform(0, 1, 400).astype(np.float32), truth


def _add_truth(state: RunState, pts, truth) -> None:
    for objective, labels in truth.items():
        state.gt[objective].add(pts, labels)


def _gt_cells(state: RunState) -> int:
    return sum(len(gt) for gt in state.gt.values())


def _same(a: RunState, b: RunState, timer: bool = True) -> None:
    for name in a.grids:
        ca, cb = a.grids[name].to_cells(), b.grids[name].to_cells()
        for field in ("keys", "alpha", "beta", "sum_p", "end_count"):
            np.testing.assert_array_equal(getattr(ca, field), getattr(cb, field))
    assert set(a.gt) == set(b.gt)
    for objective in a.gt:
        for x, y in zip(a.gt[objective].counts(), b.gt[objective].counts(), strict=True):
            np.testing.assert_array_equal(x, y)
    if timer:
        assert dict(a.timer.samples) == dict(b.timer.samples)


def _new_state(tmp_path, track: bool):
    """(config, methods, empty state) of a small dynmap + all-static run."""
    cfg = make_run_config(data=str(tmp_path), methods=["dynmap", "all-static"],
                          mapping={"max_range": 10.0, "no_return_range": 5.0,
                                   "track_probability": track})
    methods = build_methods(cfg)
    return cfg, methods, RunState.new(cfg, methods)


def test_checkpoint_parts_replay_bit_for_bit_and_stay_bounded(tmp_path):
    cfg, methods, state = _new_state(tmp_path, track=False)
    rng = np.random.default_rng(0)
    folder = tmp_path / "checkpoint"
    sizes = []  # bytes of the checkpoint folder's parts after each save
    for k in range(16):
        # the sensor moves on (later scans change only the cells near them), then stands
        origin, pts, p, truth = _scan(rng, 15.0 * min(k, 6))
        for grid in state.grids.values():
            grid.insert_world(pts, origin, p)
        _add_truth(state, pts, truth)
        state.scans += 1
        state.timer.add("insertion", 0.01 * k + 1e-7)
        if k % 3 == 0:  # a stage without a sample every scan
            state.timer.add("scoring", 0.5 + k)
        # the network one scan ahead (it runs beside the insertion): not saved yet
        state.timer.samples["network"] = [0.02 * j for j in range(k + 2)]
        state.timer.add("checkpoint write", 1.0)  # never saved
        state.save(folder, k + 1, cfg)
        saved_state = json.loads((folder / "state.json").read_text())
        assert "timer" not in saved_state  # the samples live in the parts
        parts = saved_state["parts"]
        with np.load(folder / parts[-1]) as part:  # only the samples since the last part
            if len(parts) > 1:
                assert part["timer/insertion"].tolist() == [0.01 * k + 1e-7]
            assert "timer/checkpoint write" not in part.files
        assert sorted(f.name for f in folder.glob("part-*.npz")) == sorted(parts)
        sizes.append(sum((folder / f).stat().st_size for f in parts))
        loaded, nxt = RunState.load(folder, cfg, methods)
        assert nxt == k + 1 and loaded.scans == k + 1
        want = {st: v[:k + 1] for st, v in state.timer.samples.items()
                if not st.startswith("checkpoint")}
        assert dict(loaded.timer.samples) == want
        _same(state, loaded, timer=False)
        if k == 6:  # a part holds only what changed: far less than the whole state
            last = json.loads((folder / "state.json").read_text())["parts"][-1]
            total = sum(g.num_cells for g in state.grids.values()) + _gt_cells(state)
            with np.load(folder / last) as part:
                assert sum(len(part[k]) for k in part.files
                           if k.endswith("keys") or k.endswith("cells")) < 0.5 * total
    # rewriting the same cells, the parts are compacted: within three times the state
    total = sum(g.num_cells for g in state.grids.values()) + _gt_cells(state)
    saved = json.loads((folder / "state.json").read_text())
    assert saved["part_cells"] <= 3 * total and len(saved["parts"]) < 16
    assert min(np.diff(sizes)) < 0  # the folder shrank at a compaction
    # a state loaded from a checkpoint goes on checkpointing from there
    loaded, _ = RunState.load(folder, cfg, methods)
    origin, pts, p, truth = _scan(rng, 200.0)
    for s, name in ((state, "a"), (loaded, "b")):
        shutil.copytree(folder, tmp_path / name)
        for grid in s.grids.values():
            grid.insert_world(pts, origin, p)
        _add_truth(s, pts, truth)
        s.save(tmp_path / name, 13, cfg)
    _same(RunState.load(tmp_path / "a", cfg, methods)[0],
          RunState.load(tmp_path / "b", cfg, methods)[0])


def test_insertion_threads_leave_the_network_a_core(monkeypatch):
    """Two insertion threads only where they have two cores to themselves: 2 cores when the
    insertion runs alone, 4 when it overlaps the network; an explicit number always wins."""
    import pytest

    from dynmap.pipeline.mapping.state import insert_threads

    cases = [(1, True, 1), (2, True, 1), (3, True, 1), (4, True, 2), (8, True, 2),
             (1, False, 1), (2, False, 2)]
    for cores, overlap, want in cases:
        monkeypatch.setattr("dynmap.resources.available_cores", lambda c=cores: c)
        assert insert_threads(make_run_config(data=".", overlap=overlap)) == want, \
            (cores, overlap)
        assert insert_threads(make_run_config(data=".", overlap=overlap,
                                              insert_threads=2)) == 2
    with pytest.raises(ValueError):
        make_run_config(data=".", insert_threads=3)


def test_a_checkpoint_of_the_earlier_format_keeps_its_timings_through_the_next(tmp_path):
    """Earlier versions kept every timer sample in state.json, none in the parts: loaded,
    the next checkpoint must write them all into its part."""
    cfg = make_run_config(data=str(tmp_path), methods=["all-static"],
                          mapping={"max_range": 10.0, "no_return_range": 5.0})
    methods = build_methods(cfg)
    state = RunState.new(cfg, methods)
    rng = np.random.default_rng(1)
    folder = tmp_path / "checkpoint"
    for k in range(2):
        origin, pts, p, truth = _scan(rng, 5.0 * k)
        for grid in state.grids.values():
            grid.insert_world(pts, origin, p)
        state.scans += 1
        state.timer.add("insertion", 0.1 + k)
        state.save(folder, k + 1, cfg)
    # rewrite it as the earlier format: samples in state.json, none in the parts
    saved = json.loads((folder / "state.json").read_text())
    saved["timer"] = {"insertion": [0.1, 1.1]}
    for name in saved["parts"]:
        with np.load(folder / name) as part:
            arrays = {k: part[k] for k in part.files if not k.startswith("timer/")}
        np.savez(folder / name, **arrays)
    (folder / "state.json").write_text(json.dumps(saved))
    old, nxt = RunState.load(folder, cfg, methods)
    assert old.timer.samples["insertion"] == [0.1, 1.1]
    old.scans += 1
    old.timer.add("insertion", 2.1)
    old.save(folder, nxt + 1, cfg)
    again, _ = RunState.load(folder, cfg, methods)
    assert again.timer.samples["insertion"] == [0.1, 1.1, 2.1]


def test_compacted_parts_replay_as_the_parts_they_were_made_of(tmp_path):
    """Compaction (in the writer, on disk, one segment at a time) keeps per block and per
    ground-truth cell the latest part's values, also when a compacted part is compacted
    again, and the timer samples in order; a run killed right after the part (before the
    compaction) resumes from the parts it names."""
    from dynmap.pipeline.mapping.state import compact_parts

    cfg, methods, state = _new_state(tmp_path, track=True)
    rng = np.random.default_rng(3)
    folder = tmp_path / "checkpoint"
    compacted = set()
    for k in range(30):
        origin, pts, p, truth = _scan(rng, 8.0 * min(k, 10))  # drives on, then stands
        for grid in state.grids.values():
            grid.insert_world(pts, origin, p)
        _add_truth(state, pts, truth)
        state.scans += 1
        state.timer.add("insertion", 0.001 * k)
        snap = state.snapshot(k + 1, cfg)
        if snap.compact is not None:
            # killed before compacting: the checkpoint is the parts, complete
            before = tmp_path / f"before-{k}"
            shutil.copytree(folder, before) if folder.exists() else before.mkdir()
            type(snap)(snap.part, snap.arrays, snap.state).write(before)
            _same(state, RunState.load(before, cfg, methods)[0], timer=False)
        snap.write(folder)
        parts = json.loads((folder / "state.json").read_text())["parts"]
        assert sorted(f.name for f in folder.glob("part-*.npz")) == sorted(parts)
        compacted.update(p for p in parts if p.endswith("-all.npz"))
        loaded, _ = RunState.load(folder, cfg, methods)
        _same(state, loaded, timer=False)
        assert loaded.timer.samples["insertion"] == state.timer.samples["insertion"]
    assert len(compacted) >= 2  # a compacted part was compacted again
    with np.load(folder / parts[0]) as part:
        segments = {f.split("/")[0] for f in part.files if f.startswith("seg")}
    assert len(segments) > 1
    # compacting the parts of the final checkpoint once more: the same state, the cells
    # it reports are the ones it holds, and none is held twice
    shifts = {name: g._shift for name, g in state.grids.items()}
    cells = compact_parts(folder, parts, "part-again.npz", shifts)
    with np.load(folder / "part-again.npz") as part:
        keys = {}
        for f in part.files:
            if f.endswith("/keys") or f.endswith("/cells"):
                keys.setdefault(f.split("/", 1)[1], []).append(part[f])
    assert cells == sum(len(a) for v in keys.values() for a in v)
    for name, arrays in keys.items():
        both = np.concatenate(arrays)
        assert len(np.unique(both, axis=0)) == len(both), name
    saved = json.loads((folder / "state.json").read_text())
    (folder / "state.json").write_text(json.dumps({**saved, "parts": ["part-again.npz"]}))
    _same(state, RunState.load(folder, cfg, methods)[0], timer=False)
