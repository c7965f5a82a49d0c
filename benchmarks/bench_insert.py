"""Time object insertion per scan, next to what a training scan costs anyway.

On the real KITTI training frames in ../shared/data/kitti_object_train where present (the
bank of real objects is cut from the other frames; else the embedded synthetic scan, with
simulated objects only). Per scan, single-threaded, median milliseconds:

* ``beams``: the scan as beams (points and empty pixels) and its ground grid;
* ``synthetic`` / ``bank`` / ``mixed``: inserting 4 objects (beams included), simulated,
  real (rotated or re-cast), or half and half (the default mix);
* ``mixed+hn``: ``mixed`` and two static hard negatives (``hard_negatives_per_scan``);
* ``images``: the 20 training images of the scan (4 projections, 16 augmentations), without
  and with insertion (``mixed``, probability 1);
* ``step``: one training step of the ``light`` network on a batch of 8 images (a scan's 20
  images take 2.5 of them).

    python benchmarks/bench_insert.py [--repeats 10] [--scans 6]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--scans", type=int, default=6)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from dynmap.io.kitti import read_bin
    from dynmap.io.readers import open_dataset
    from dynmap.model import build_model
    from dynmap.model.insert import InsertConfig, Insertion, ScanBeams, insert_objects
    from dynmap.model.object_bank import build_object_bank, labelled_scan_from_frame
    from dynmap.model.samples import SampleConfig, point_labels, scan_samples
    from dynmap.model.training import masked_cross_entropy
    from dynmap.projection import scan_rings
    from dynmap.sensors import HDL64E

    sensor = HDL64E
    root = ROOT.parent / "shared" / "data" / "kitti_object_train" / "training"
    scans, keys = [], []
    if root.exists():
        reader = open_dataset(root, "kitti-object", sensor=sensor)
        for i in range(len(reader)):
            f = reader[i]
            ring = scan_rings(f.points, sensor, None, ordered=True)
            scans.append((f.points, f.intensity, ring, point_labels(f), f))
            keys.append(i)
        source = f"real KITTI training frames ({len(scans)}, first {args.scans} timed)"
    else:
        from dynmap.resources import embedded_scan_path

        pts, inten, _ = read_bin(embedded_scan_path())
        scans = [(pts, inten, scan_rings(pts, sensor, None, ordered=True),
                  np.zeros(len(pts), np.uint8), None)]
        keys = [0]
        source = "embedded synthetic scan (no bank)"
    bank = None
    if scans[0][4] is not None:
        bank = build_object_bank([labelled_scan_from_frame(f, lab, ring, key=k)
                                  for (_, _, ring, lab, f), k in zip(scans, keys, strict=True)],
                                 sensor)
    base = InsertConfig(enabled=True, probability=1.0, objects_per_scan=(4, 4))
    configs = {"synthetic": base.model_copy(update={"synthetic_share": 1.0}),
               "bank": base.model_copy(update={"synthetic_share": 0.0}),
               "mixed": base,
               # the mixed insertions and two static hard negatives (wall faces, bins, ...)
               "mixed+hn": base.model_copy(update={"hard_negatives_per_scan": (2, 2)})}
    sample_cfg = SampleConfig()
    net = build_model("light", 3, seed=0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x = torch.randn(8, 3, 64, 512)
    y = torch.randint(0, 3, (8, 64, 512))

    def step():
        loss = masked_cross_entropy(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step_ms = median_ms(step, max(3, args.repeats // 2))
    rows = []
    for n, (pts, inten, ring, lab, _) in enumerate(scans[:args.scans]):
        key = keys[n]
        seeds = iter(range(10**6))
        row = [len(pts), median_ms(lambda pts=pts, inten=inten, ring=ring, lab=lab:
                                   ScanBeams.build(pts, inten, ring, lab, sensor), args.repeats)]
        for name, cfg in configs.items():
            if name != "synthetic" and bank is None:
                row.append(float("nan"))
                continue
            row.append(median_ms(lambda pts=pts, inten=inten, ring=ring, lab=lab, cfg=cfg,
                                 key=key, seeds=seeds:
                                 insert_objects(pts, inten, ring, lab, sensor, cfg,
                                                np.random.default_rng(next(seeds)), bank, key),
                                 args.repeats))
        insertion = Insertion(configs["mixed"], bank)
        for ins in (None, insertion):
            row.append(median_ms(lambda pts=pts, inten=inten, ring=ring, lab=lab, ins=ins,
                                 key=key, seeds=seeds:
                                 scan_samples(pts, inten, lab, sensor, "camera", sample_cfg,
                                              np.random.default_rng(next(seeds)), ring, ins,
                                              key), max(3, args.repeats // 2)))
        rows.append(row)
    print(f"object insertion per scan, {source}, 1 thread, median [ms]")
    head = ("points", "beams", "synth", "bank", "mixed", "mixed+hn", "imgs", "imgs+ins")
    print(" ".join(f"{h:>9s}" for h in head))
    for r in rows:
        print(f"{r[0]:9d} " + " ".join(f"{v:9.1f}" for v in r[1:]))
    med = np.nanmedian(np.array([r[1:] for r in rows], dtype=float), axis=0)
    print(f"{'median':>9s} " + " ".join(f"{v:9.1f}" for v in med))
    print(f"light training step, batch of 8 images 64x512: {step_ms:.0f} ms "
          f"(a scan's 20 images: {2.5 * step_ms:.0f} ms)")
    imgs, imgs_ins = med[5], med[6]
    print(f"insertion (mixed) adds {imgs_ins - imgs:.0f} ms to the {imgs:.0f} ms of a scan's "
          f"20 images; with the training steps a scan costs {imgs + 2.5 * step_ms:.0f} ms "
          f"without, {imgs_ins + 2.5 * step_ms:.0f} ms with insertion; two hard negatives "
          f"add {med[4] - med[3]:.0f} ms")


if __name__ == "__main__":
    main()
