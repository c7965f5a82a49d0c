"""The training loop: loss goes down, resume is exact, data split, loss and weights."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

import tiny_lidar
from dynmap.io.readers import open_dataset
from dynmap.model.insert import InsertConfig
from dynmap.model.samples import point_labels
from dynmap.model.training import (
    ScanImages,
    ScanSet,
    TrainConfig,
    Trainer,
    TrainingScans,
    masked_cross_entropy,
    mix_columns,
    object_pixel_weights,
    parse_class_weights,
)
from dynmap.projection import project_scan, scan_rings
from dynmap.sensors import VLP16

SMALL = {"widths": [8, 8, 16, 16]}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return tiny_lidar.write_semantickitti(tmp_path_factory.mktemp("seq") / "00", 4, seed=1)


def _sets(seq, train=(0, 1, 2), val=(3,)):
    r = open_dataset(seq, "semantickitti", sensor=VLP16)
    return (ScanSet(r, point_labels, VLP16, "semantic", True, list(train)),
            ScanSet(r, point_labels, VLP16, "semantic", True, list(val)) if val else None)


def _cfg(**kw):
    base = dict(epochs=2, model_kwargs=SMALL, channels=["rangediff", "intensity"], lr=3e-3,
                origin_shifts=1, augment_per_image=2, threads=1)
    return TrainConfig(**{**base, **kw})


def test_two_epochs_lower_the_loss_and_validate(seq):
    train, val = _sets(seq)
    t = Trainer(_cfg(), train, val)
    hist = t.fit()
    assert [h["epoch"] for h in hist] == [1, 2]
    assert hist[1]["loss"] < hist[0]["loss"]
    assert all(0 <= h["val_iou_mean"] <= 1 for h in hist)
    assert hist[0]["images"] == 3 * 6 and t.batches_per_epoch == math.ceil(18 / 8)
    assert t.best_epoch in (1, 2)
    meta = t.meta()
    assert meta["channels"] == ["rangediff", "intensity"] and len(meta["means"]) == 2
    assert meta["sensor"]["cols"] == 1024 and meta["label_kind"] == "semantic"


def _snapshot(payload):
    buf = io.BytesIO()
    torch.save(payload, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)  # what a resumed run reads from disk


class Killed(Exception):
    pass


def test_resume_after_epoch_one_ends_like_an_uninterrupted_run(seq):
    train, val = _sets(seq)
    cfg = _cfg(epochs=3)
    full = Trainer(cfg, train, val)
    full.fit()
    saved = {}

    def kill_after_first(tr, rec):
        saved["ckpt"] = _snapshot(tr.checkpoint())
        if rec.epoch == 1:
            raise Killed

    first = Trainer(cfg, train, val)
    with pytest.raises(Killed):
        first.fit(on_epoch_end=kill_after_first)
    resumed = Trainer(cfg, train, val, state=saved["ckpt"])
    assert resumed.epoch == 1 and len(resumed.history) == 1
    seen = []
    resumed.fit(on_epoch_end=lambda tr, rec: seen.append(rec.epoch))
    assert seen == [2, 3]  # continues at epoch 2
    for k, v in full.net.state_dict().items():
        assert torch.equal(v, resumed.net.state_dict()[k]), k
    timing = ("seconds", "images_per_s")
    for a, b in zip(full.history, resumed.history, strict=True):
        assert {k: v for k, v in a.items() if k not in timing} == \
            {k: v for k, v in b.items() if k not in timing}
    assert resumed.scheduler.last_epoch == full.scheduler.last_epoch
    np.testing.assert_array_equal(resumed.means, full.means)


def test_a_model_only_checkpoint_cannot_resume(seq):
    train, _ = _sets(seq, val=())
    t = Trainer(_cfg(epochs=1), train)
    with pytest.raises(ValueError, match="no training state"):
        Trainer(_cfg(epochs=1), train, state=_snapshot(t.checkpoint(training_state=False)))


def test_means_are_over_the_training_scans_valid_pixels(seq):
    train, _ = _sets(seq, val=())
    t = Trainer(_cfg(epochs=1, channels=["range", "intensity"]), train)
    vals = [[], []]
    for i in train.indices:
        f = train.frames[i]
        ri = project_scan(f.points, f.intensity, VLP16,
                          ring=scan_rings(f.points, VLP16, ordered=True))
        vals[0].append(ri.range[ri.valid])
        vals[1].append(ri.intensity[ri.valid])
    for c in range(2):
        v = np.concatenate(vals[c]).astype(np.float64)
        assert t.means[c] == pytest.approx(v.mean(), rel=1e-6)
        assert t.stds[c] == pytest.approx(v.std(), rel=1e-5)
    assert t.class_counts[:2].sum() == sum(len(v) for v in vals[0])  # every pixel labelled
    mean_only = Trainer(_cfg(epochs=1, channels=["range"], normalize="mean"), train)
    assert mean_only.stds is None and mean_only.meta()["stds"] is None


def test_scan_images_split_between_processes_and_workers(seq):
    train, _ = _sets(seq, train=(0, 1, 2, 3), val=())
    cfg = _cfg().sample_config(use_rings=True)
    parts = [ScanImages(train, cfg, 0, None, None, rank=r, world=3) for r in range(3)]
    orders = [[k for _, k, _ in p.scan_order()] for p in parts]
    assert all(len(o) == 2 for o in orders)  # 4 scans padded to 6 for 3 processes
    assert set(sum(orders, [])) == {0, 1, 2, 3}
    data = ScanImages(train, cfg, 0, None, None, shuffle_buffer=5)
    data.set_epoch(1)
    a = [y for _, y in data]
    assert len(a) == 4 * cfg.images_per_scan
    b = [y for _, y in data]
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))  # seeded
    loader = DataLoader(data, batch_size=5, num_workers=2)
    batches = list(loader)
    assert len(batches) == data.batches(5, 2)
    assert sum(len(x) for x, _ in batches) == len(a)
    x, y = batches[0]
    assert x.dtype == torch.float32 and y.dtype == torch.int64 and x.shape[1:] == (2, 16, 256)


def test_channel_dropout_blanks_only_that_channel_of_some_images(seq):
    train, _ = _sets(seq, train=(0, 1, 2, 3), val=())
    cfg = _cfg().sample_config(use_rings=True)
    means, stds = np.array([2.0, 0.3]), np.array([1.5, 0.2])
    plain = ScanImages(train, cfg, 0, means, stds, shuffle_buffer=0)
    none = ScanImages(train, cfg, 0, means, stds, shuffle_buffer=0,
                      channel_dropout={"intensity": 0.0})
    half = ScanImages(train, cfg, 0, means, stds, shuffle_buffer=0,
                      channel_dropout={"intensity": 0.5})
    a, b, c = list(plain), list(none), list(half)
    assert all(torch.equal(x[0], y[0]) for x, y in zip(a, b, strict=True))
    blanked = 0
    empty = -means[1] / stds[1]  # an empty pixel's normalised value
    for (xa, ya), (xc, yc) in zip(a, c, strict=True):
        assert torch.equal(ya, yc) and torch.equal(xa[0], xc[0])  # rangeDiff, labels kept
        if not torch.equal(xa[1], xc[1]):
            blanked += 1
            values = set(np.round(xc[1].numpy().ravel(), 5).tolist())
            assert values <= {0.0, round(float(empty), 5)}  # valid pixels at the mean
    assert 0.2 * len(a) < blanked < 0.8 * len(a)
    with pytest.raises(ValueError, match="channel_dropout"):
        _cfg(channel_dropout={"range": 0.5})
    with pytest.raises(ValueError, match="channel_dropout"):
        _cfg(channel_dropout={"intensity": 1.5})


def _mix_reference(x, y, x2, y2, start, width):
    """Column by column, the plain way."""
    x, y = x.clone(), y.clone()
    for c in range(x.shape[-1]):
        if start <= c < start + width:
            x[:, :, c] = x2[:, :, c]
            y[:, c] = y2[:, c]
    return x, y


@pytest.mark.parametrize("start,width", [(0, 0), (0, 5), (3, 4), (6, 10), (-2, 4), (0, 99)])
def test_mix_columns_matches_a_column_loop(start, width):
    g = torch.Generator().manual_seed(start + 7 * width + 20)
    x, x2 = torch.randn(3, 4, 9, generator=g), torch.randn(3, 4, 9, generator=g)
    y, y2 = torch.randint(0, 3, (4, 9), generator=g), torch.randint(0, 3, (4, 9), generator=g)
    keep = x.clone(), y.clone(), x2.clone(), y2.clone()
    got = mix_columns(x, y, x2, y2, start, width)
    want = _mix_reference(x, y, x2, y2, start, width)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    for a, b in zip((x, y, x2, y2), keep, strict=True):
        assert torch.equal(a, b)  # inputs untouched
    with pytest.raises(ValueError, match="one shape"):
        mix_columns(x, y, x2[:, :, :5], y2[:, :5], 0, 2)
    with pytest.raises(ValueError, match="width"):
        mix_columns(x, y, x2, y2, 0, -1)


def test_column_mix_swaps_spans_between_scans_and_is_off_by_default(seq):
    train, _ = _sets(seq, train=(0, 1, 2, 3), val=())
    cfg = _cfg().sample_config(use_rings=True)
    means, stds = np.array([2.0, 0.3]), np.array([1.5, 0.2])
    plain = list(ScanImages(train, cfg, 0, means, stds, shuffle_buffer=12))
    off = list(ScanImages(train, cfg, 0, means, stds, shuffle_buffer=12, column_mix=0.0))
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
               for a, b in zip(plain, off, strict=True))  # no draw without it
    data = ScanImages(train, cfg, 0, means, stds, shuffle_buffer=12, column_mix=1.0,
                      column_mix_width=(8, 40))
    mixed = list(data)
    assert len(mixed) == len(plain)
    assert all(torch.equal(a[0], b[0]) for a, b in zip(mixed, list(data), strict=True))
    pool = [x for x, _ in plain]
    changed = 0
    for (xa, ya), (xm, ym) in zip(plain, mixed, strict=True):
        diff = (xa != xm).any(dim=(0, 1)) | (ya != ym).any(dim=0)
        if not diff.any():
            continue
        changed += 1
        cols = torch.nonzero(diff).ravel()
        a, b = int(cols.min()), int(cols.max()) + 1
        assert b - a <= 40  # one span, at most the widest
        assert torch.equal(xm[..., :a], xa[..., :a]) and torch.equal(xm[..., b:], xa[..., b:])
        # the span is the same columns of another image of the epoch
        assert any(torch.equal(xm[..., a:b], p[..., a:b]) for p in pool
                   if not torch.equal(p, xa))
    # the last images leave with no other scan left in the buffer: those stay as they were
    assert 0.5 * len(plain) < changed < len(plain)
    with pytest.raises(ValueError, match="column_mix"):
        _cfg(column_mix=1.5)
    with pytest.raises(ValueError, match="column_mix_width"):
        _cfg(column_mix_width=(10, 5))


def test_camera_shift_reaches_the_samples_and_is_off_by_default():
    assert _cfg().sample_config(use_rings=True).camera_shift == 0
    assert _cfg(camera_shift=64).sample_config(use_rings=True).camera_shift == 64
    with pytest.raises(ValueError, match="camera_shift"):
        _cfg(camera_shift=-1)


def test_masked_cross_entropy_with_pixel_weights_matches_a_plain_sum():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 2, 4, 8, generator=g, dtype=torch.float64)
    target = torch.randint(0, 3, (2, 4, 8), generator=g)
    pw = torch.rand(2, 4, 8, generator=g, dtype=torch.float64) * 5
    for cw in (None, torch.tensor([0.3, 2.0], dtype=torch.float64)):
        logp = torch.log_softmax(logits, 1)
        num = den = 0.0
        for n, i, j in np.ndindex(2, 4, 8):
            t = int(target[n, i, j])
            if t == 2:
                continue
            w = float(pw[n, i, j]) * (1.0 if cw is None else float(cw[t]))
            num += -w * float(logp[n, t, i, j])
            den += w
        got = masked_cross_entropy(logits, target, cw, pixel_weight=pw)
        assert math.isclose(float(got), num / den, rel_tol=1e-12)
        ones = masked_cross_entropy(logits, target, cw, pixel_weight=torch.ones_like(pw))
        assert torch.allclose(ones, masked_cross_entropy(logits, target, cw))
    zero = masked_cross_entropy(logits, torch.full((2, 4, 8), 2), pixel_weight=pw)
    assert zero.item() == 0


def _components_reference(mask: np.ndarray) -> np.ndarray:
    """8-connected components by a plain flood fill (labels 1..K, 0 off the mask)."""
    out = np.zeros(mask.shape, int)
    k = 0
    for start in zip(*np.nonzero(mask), strict=True):
        if out[start]:
            continue
        k += 1
        stack = [start]
        out[start] = k
        while stack:
            i, j = stack.pop()
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if (0 <= a < mask.shape[0] and 0 <= b < mask.shape[1] and mask[a, b]
                            and not out[a, b]):
                        out[a, b] = k
                        stack.append((a, b))
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("exponent,cap", [(1.0, 1e9), (0.5, 1e9), (1.0, 3.0), (0.25, 2.0)])
def test_object_pixel_weights_match_a_flood_fill_reference(seed, exponent, cap):
    rng = np.random.default_rng(seed)
    target = rng.choice([0, 1, 2], size=(3, 12, 20), p=[0.55, 0.3, 0.15])
    target[2] = 0
    target[2, 3:6, 4:9] = 1  # one object only: weights stay 1
    got = object_pixel_weights(target, exponent, cap)
    assert got.dtype == np.float32 and got.shape == target.shape
    for n in range(3):
        comp = _components_reference(target[n] == 1)
        expect = np.ones(target[n].shape)
        sizes = np.array([(comp == k).sum() for k in range(1, comp.max() + 1)], float)
        if len(sizes) > 1:
            share = sizes ** -exponent * sizes.sum() / (sizes ** (1 - exponent)).sum()
            for k, w in enumerate(share, 1):
                expect[comp == k] = min(w, cap)
        np.testing.assert_allclose(got[n], expect, rtol=1e-6)
        dyn = target[n] == 1
        if cap > 1e6:  # no cap: the dynamic pixels keep their total weight
            assert math.isclose(got[n][dyn].sum(), dyn.sum(), rel_tol=1e-5)
        if exponent == 1.0 and cap > 1e6:  # every object the same total weight
            totals = [got[n][comp == k].sum() for k in range(1, comp.max() + 1)]
            np.testing.assert_allclose(totals, totals[0], rtol=1e-5)
    assert (object_pixel_weights(target, 0.0, cap) == 1).all()
    assert (object_pixel_weights(np.zeros((1, 4, 4), int), exponent, cap) == 1).all()


def test_masked_cross_entropy_matches_torch_and_survives_all_ignored():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 2, 4, 8, generator=g)
    target = torch.randint(0, 3, (2, 4, 8), generator=g)
    ref = F.cross_entropy(logits, target, ignore_index=2)
    assert torch.allclose(masked_cross_entropy(logits, target), ref)
    w = torch.tensor([0.3, 2.0])
    ref_w = F.cross_entropy(logits, target, weight=w, ignore_index=2)
    assert torch.allclose(masked_cross_entropy(logits, target, w), ref_w)
    logits.requires_grad_(True)
    zero = masked_cross_entropy(logits, torch.full((2, 4, 8), 2))
    zero.backward()
    assert zero.item() == 0 and torch.isfinite(logits.grad).all()


def test_class_weights_parsing():
    assert parse_class_weights("none", None) is None
    np.testing.assert_allclose(parse_class_weights("auto", np.array([90, 10, 5])),
                               [100 / 180, 100 / 20])
    assert parse_class_weights("auto", np.array([10, 0, 0])) is None
    np.testing.assert_allclose(parse_class_weights("1,4.5", None), [1, 4.5])
    for bad in ("1", "a,b", "1,-1", "1,2,3"):
        with pytest.raises(ValueError):
            parse_class_weights(bad, None)
    with pytest.raises(ValueError):
        TrainConfig(class_weights="heavy")
    with pytest.raises(ValueError):
        TrainConfig(channels=["range", "colour"])


def _mixed(seq, share=0.5):
    r = open_dataset(seq, "semantickitti", sensor=VLP16)
    main = ScanSet(r, point_labels, VLP16, "semantic", True, [0, 1], name="main")
    other = ScanSet(r, point_labels, VLP16, "semantic", True, [1, 2, 3], name="other")
    return TrainingScans([main, other], [None, share])


def test_mixed_sources_walk_through_the_mixed_source_before_repeating(seq):
    mix = _mixed(seq, share=1.0)  # 2 main scans per epoch -> 2 of the other's 3 per epoch
    assert mix.per_epoch() == [2, 2] and len(mix) == 4
    drawn = []
    for epoch in range(6):
        items = mix.epoch_items(seed=5, epoch=epoch)
        assert [k for j, k, _ in items if j == 0] == [0, 1]  # the main set: all, every epoch
        drawn += [k for j, k, _ in items if j == 1]
    # 12 draws from 3 scans: every cycle of 3 holds each scan once
    for c in range(4):
        assert sorted(drawn[3 * c:3 * c + 3]) == [0, 1, 2]
    assert mix.epoch_items(5, 3) == mix.epoch_items(5, 3)
    assert mix.epoch_items(5, 3) != mix.epoch_items(6, 3)
    big = _mixed(seq, share=3.0)  # 6 draws per epoch from 3 scans: each twice, told apart
    items = [(k, o) for j, k, o in big.epoch_items(0, 0) if j == 1]
    assert sorted(items) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    with pytest.raises(ValueError, match="every scan"):
        TrainingScans(mix.sources, [0.5, None])
    with pytest.raises(ValueError, match="> 0"):
        TrainingScans(mix.sources, [None, 0.0])


def test_mixed_training_sees_every_source_with_its_own_images(seq):
    mix = _mixed(seq, share=0.5)  # 2 main + 1 other per epoch
    cfg = _cfg(epochs=1)
    data = ScanImages(mix, cfg.sample_config(use_rings=True), 0, None, None, shuffle_buffer=0)
    per = cfg.sample_config(use_rings=True).images_per_scan
    assert len([y for _, y in data]) == 3 * per
    order = data.scan_order()
    assert sorted((j, k) for j, k, _ in order)[:2] == [(0, 0), (0, 1)]
    # the main source's images are seeded as without mixing: the same tensors
    single = ScanImages(mix.main, cfg.sample_config(use_rings=True), 0, None, None,
                        shuffle_buffer=0)
    a = {float(x.sum()) for x, _ in single}
    b = {float(x.sum()) for x, _ in data}
    assert a <= b and len(b) > len(a)
    t = Trainer(cfg, mix)
    t.fit()
    assert t.history[0]["images"] == 3 * per
    sources = t.meta()["training_sources"]
    assert [s["name"] for s in sources] == ["main", "other"]
    assert [s["per_epoch"] for s in sources] == [2, 1]


def test_training_with_inserted_objects_is_seeded_and_resumes_exactly(tmp_path):
    """Object insertion on: the bank comes from the training scans only, a scan's images do
    not depend on when they are made, and a resumed run ends as an uninterrupted one."""
    root = tiny_lidar.write_kitti_object(tmp_path / "training", 4, seed=3)
    reader = open_dataset(root, "kitti-object", sensor=VLP16)
    train = ScanSet(reader, point_labels, VLP16, "boxes", True, [0, 1, 2])
    insert = InsertConfig(enabled=True, probability=1.0, range_bands_m=[(5.0, 20.0)],
                          range_band_weights=[1.0])
    cfg = _cfg(epochs=2, insert=insert)
    full = Trainer(cfg, train)
    bank = full.insertion.bank
    assert len(bank) > 0 and {o.source for o in bank.objects} <= {0, 1, 2}
    data = full.data
    data.set_epoch(0)
    a = [y for _, y in data]
    b = [y for _, y in data]
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    plain = ScanImages(train, full.sample_config, cfg.seed, full.means, full.stds)
    plain.set_epoch(0)
    dyn_plain = sum(int((y == 1).sum()) for _, y in plain)
    assert sum(int((y == 1).sum()) for y in a) > dyn_plain  # objects were inserted
    full.fit()
    saved = {}

    def kill_after_first(tr, rec):
        saved["ckpt"] = _snapshot(tr.checkpoint())
        raise Killed

    with pytest.raises(Killed):
        Trainer(cfg, train).fit(on_epoch_end=kill_after_first)
    resumed = Trainer(cfg, train, state=saved["ckpt"])
    resumed.fit()
    for k, v in full.net.state_dict().items():
        assert torch.equal(v, resumed.net.state_dict()[k]), k
    assert saved["ckpt"]["meta"]["train_config"]["insert"]["enabled"] is True


def test_init_from_starts_with_the_checkpoints_weights_and_normalisation(seq, tmp_path):
    from dynmap.model.checkpoint import save_checkpoint

    train, _ = _sets(seq, train=(0, 1), val=())
    first = Trainer(_cfg(epochs=1), train)
    first.fit()
    ckpt = tmp_path / "pre.pt"
    save_checkpoint(ckpt, first.net, first.meta())
    other, _ = _sets(seq, train=(2, 3), val=())
    tuned = Trainer(_cfg(epochs=1, init_from=str(ckpt), seed=4), other)
    for (k, a), b in zip(first.net.state_dict().items(), tuned.net.state_dict().values(),
                         strict=True):
        assert torch.equal(a, b), k
    np.testing.assert_array_equal(tuned.means, first.means)
    np.testing.assert_array_equal(tuned.stds, first.stds)
    fresh = Trainer(_cfg(epochs=1), other)
    assert not np.array_equal(fresh.means, first.means)  # other scans, other statistics
    tuned.fit()
    assert tuned.meta()["init_from"] == str(ckpt)
    with pytest.raises(ValueError, match="channels"):
        Trainer(_cfg(epochs=1, init_from=str(ckpt), channels=["range"]), other)
    with pytest.raises(ValueError, match="network"):
        Trainer(_cfg(epochs=1, init_from=str(ckpt), model_kwargs={"widths": [8, 8, 8, 16]}),
                other)


def _iou_loss_reference(probs, target, ignore=2):
    """Mean over present classes of 1 − IoU of the hard (one-hot) prediction, plain loops."""
    pred = probs.argmax(1).ravel().tolist()
    lab = target.ravel().tolist()
    out = []
    for c in range(probs.shape[1]):
        tp = sum(1 for p, t in zip(pred, lab, strict=True) if t != ignore and p == c and t == c)
        fp = sum(1 for p, t in zip(pred, lab, strict=True) if t != ignore and p == c and t != c)
        fn = sum(1 for p, t in zip(pred, lab, strict=True) if t == c and p != c)
        if tp + fn:
            out.append(1 - tp / (tp + fp + fn))
    return float(np.mean(out)) if out else 0.0


@pytest.mark.parametrize("seed", range(6))
def test_lovasz_softmax_is_one_minus_iou_for_one_hot_predictions(seed):
    from dynmap.model.training import lovasz_softmax

    g = torch.Generator().manual_seed(seed)
    target = torch.randint(0, 3, (2, 4, 6), generator=g)  # 2 = ignore
    if seed == 0:
        target[target == 1] = 0  # one class absent
    # one-hot logits: softmax within e-80 of the argmax
    pred = torch.randint(0, 2, (2, 4, 6), generator=g)
    logits = 80.0 * F.one_hot(pred, 2).permute(0, 3, 1, 2).double()
    got = float(lovasz_softmax(logits.double(), target))
    want = _iou_loss_reference(torch.softmax(logits.double(), 1).numpy(), target.numpy())
    assert got == pytest.approx(want, abs=1e-9)
    soft = torch.randn(2, 2, 4, 6, generator=g, requires_grad=True)
    loss = lovasz_softmax(soft, target)
    loss.backward()
    assert soft.grad is not None and torch.isfinite(soft.grad).all()
    all_ignored = torch.full((1, 2, 2), 2)
    assert float(lovasz_softmax(torch.zeros(1, 2, 2, 2), all_ignored)) == 0.0


def test_training_with_the_lovasz_loss_runs(seq):
    train, val = _sets(seq)
    t = Trainer(_cfg(epochs=1, loss="cross-entropy+lovasz"), train, val)
    hist = t.fit()
    assert np.isfinite(hist[0]["loss"]) and t.meta()["train_config"]["loss"] == \
        "cross-entropy+lovasz"


def test_object_balance_changes_the_loss_and_is_kept_in_the_meta(seq):
    train, val = _sets(seq)
    losses = []
    for balance in (0.0, 1.0):
        t = Trainer(_cfg(epochs=1, object_balance=balance), train, val)
        losses.append(t.fit()[0]["loss"])
        assert t.meta()["train_config"]["object_balance"] == balance
    assert np.isfinite(losses).all() and losses[0] != losses[1]
