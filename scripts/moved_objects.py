"""Does a model find an object for what it is, or for where it stood? A check of place
memorisation that needs no validation data: every real object of the chosen classes in a
labelled KITTI object folder (usually the *training* frames) is cut out of its scan and put
back, as the sensor saw it (turned about the sensor's axis, range, elevations and beams
kept: :meth:`dynmap.model.insert.ScanInserter.bank_rotate`)

* at its own place (the check that cutting and putting back changes nothing),
* at other azimuths of its own scan (its shadow stays where it stood), and
* at the same azimuths of the other scans (or of the scans of ``--into``),

and the share of its points the model finds (p > 0.5, camera view, as ``dynmap evaluate``
computes it) is reported per object and pooled. A model that learnt the object finds it in
all three; one that learnt the scene finds it only at its own place. Example::

    python scripts/moved_objects.py --model light \\
        --data ../shared/data/kitti_object_train/training --out moved.json

``--data ../shared/data/kitti_object/training --into …/kitti_object_train/training`` asks
the same of the validation frames' objects, put into the training scans.

Prints a table and writes the numbers to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="light", help="shipped name or checkpoint path")
    ap.add_argument("--data", required=True, help="KITTI object training/ folder")
    ap.add_argument("--into", default=None,
                    help="KITTI object folder whose scans the objects also go into (default: "
                    "the other scans of --data)")
    ap.add_argument("--classes", default="pedestrian,cyclist",
                    help="object classes to move (of car, van, truck, pedestrian, cyclist)")
    ap.add_argument("--azimuths", default="-40:40:5",
                    help="azimuths to try, FROM:TO:STEP [deg] (the camera sees about ±40°; "
                    "write --azimuths=-30:30:10 for a negative FROM)")
    ap.add_argument("--min-points", type=int, default=30, help="objects with fewer are skipped")
    ap.add_argument("--threads", type=int, default=None, help="inference threads")
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    args = ap.parse_args(argv)

    from dynmap.io.atomic import atomic_write_text
    from dynmap.io.readers import open_dataset
    from dynmap.model.insert import InsertConfig, ScanInserter
    from dynmap.model.object_bank import (
        INSERT_CLASSES,
        build_object_bank,
        labelled_scan_from_frame,
    )
    from dynmap.model.predictor import Predictor
    from dynmap.model.samples import point_labels
    from dynmap.projection import scan_rings

    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    unknown = sorted(set(classes) - set(INSERT_CLASSES[1:]))  # [0]: "none"
    if not classes or unknown:
        ap.error(f"--classes: unknown {unknown or 'none given'}; known: "
                 f"{', '.join(INSERT_CLASSES[1:])}")
    try:
        lo, hi, step = (float(v) for v in args.azimuths.split(":"))
    except ValueError:
        ap.error(f"--azimuths must be FROM:TO:STEP in degrees, got {args.azimuths!r}")
    if step <= 0 or hi < lo:
        ap.error(f"--azimuths needs FROM <= TO and STEP > 0, got {args.azimuths!r}")
    azimuths = np.radians(np.arange(lo, hi + step / 2, step))
    predictor = Predictor(args.model, threads=args.threads)
    sensor = predictor.sensor  # the model's (HDL-64E for the shipped ones)

    def load(folder):
        reader = open_dataset(folder, "kitti-object", sensor=sensor)
        scans = []
        for i in range(len(reader)):
            f = reader[i]
            ring = scan_rings(f.points, sensor, None, ordered="auto")
            scans.append((f, ring, point_labels(f)))
        return reader, scans

    reader, scans = load(args.data)
    targets = scans if args.into is None else load(args.into)[1]
    bank = build_object_bank([labelled_scan_from_frame(f, lab, ring, key=i)
                              for i, (f, ring, lab) in enumerate(scans)], sensor)
    config = InsertConfig(enabled=True, probability=1.0)
    rng = np.random.default_rng(0)

    def found(points, intensity, ring, labels, obj, azimuth):
        """Share of the object's visible points found once put at ``azimuth`` (None where
        it does not fit there or shows fewer than ``min_points`` points in the view)."""
        ins = ScanInserter(points, intensity, ring, labels, sensor, config, rng)
        if ins.bank_rotate(obj, azimuth=float(azimuth), mirror=False) is None:
            return None
        res = ins.result()
        vi, p_img = predictor.predict_view(res.points, res.intensity, res.ring, view="camera")
        p = vi.point_values(p_img)
        mine = res.inserted & np.isfinite(p)
        if mine.sum() < args.min_points:
            return None
        return float(np.mean(p[mine] > 0.5))

    rows = []
    for obj in bank.objects:
        if obj.cls not in classes or len(obj.points) < args.min_points:
            continue
        src = int(obj.source)
        f, ring, lab = scans[src]
        # the scan without the object (its labelled points inside the box grown 0.3 m)
        keep = ~(obj.box.contains(f.points, 0.3) & (lab == 1))
        cut = (f.points[keep], f.intensity[keep], ring[keep], lab[keep])
        own_az = obj.box.azimuth
        at_home = found(*cut, obj, own_az)
        tried = [a for a in azimuths
                 if abs(math.remainder(a - own_az, 2 * math.pi)) > math.radians(6)]
        away = [found(*cut, obj, a) for a in tried]
        by_azimuth = [[round(math.degrees(a), 1), v] for a, v in zip(tried, away, strict=True)
                      if v is not None]
        others = [found(g.points, g.intensity, r, lb, obj, a)
                  for j, (g, r, lb) in enumerate(targets)
                  if args.into is not None or j != src for a in azimuths]
        away = [v for v in away if v is not None]
        others = [v for v in others if v is not None]
        rows.append({"frame": reader.frame_ids[src], "class": obj.cls,
                     "distance_m": round(obj.box.distance, 1),
                     "azimuth_deg": round(math.degrees(own_az), 1), "points": len(obj.points),
                     "own_place": at_home,
                     "own_scan_moved": float(np.mean(away)) if away else None,
                     "own_scan_placements": len(away),
                     "own_scan_by_azimuth": by_azimuth,
                     "other_scans": float(np.mean(others)) if others else None,
                     "other_scan_placements": len(others)})

    def fmt(v):
        return "   –" if v is None else f"{v:4.2f}"

    print(f"model {args.model}; share of the object's points found (p > 0.5)")
    print("frame   class        dist   pts  own place  moved in own scan (n)  other scans (n)")
    for r in rows:
        print(f"{r['frame']}  {r['class']:11s} {r['distance_m']:5.1f} {r['points']:5d}"
              f"       {fmt(r['own_place'])}           {fmt(r['own_scan_moved'])} "
              f"({r['own_scan_placements']:2d})          {fmt(r['other_scans'])} "
              f"({r['other_scan_placements']:3d})")
    pooled = {k: (float(np.mean(v)) if (v := [r[k] for r in rows if r[k] is not None])
                  else None) for k in ("own_place", "own_scan_moved", "other_scans")}
    print("mean over objects: own place {}, moved in own scan {}, other scans {}".format(
        *(fmt(pooled[k]) for k in ("own_place", "own_scan_moved", "other_scans"))))
    if args.out is not None:
        atomic_write_text(args.out, json.dumps({"model": str(args.model), "data": args.data,
                                                "into": args.into, "objects": rows,
                                                "mean": pooled}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
