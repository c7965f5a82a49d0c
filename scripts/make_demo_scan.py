"""Write the packaged demo scan, ``src/dynmap/data/demo_scan.bin``.

One simulated Velodyne HDL-64E scan (KITTI .bin: float32 x, y, z, reflectance, KITTI point
order) of a small courtyard: ground, road and sidewalks with kerbs, four buildings, parked
cars, vans and a truck, two pedestrians, a cyclist, trees, a hedge, a bush, a bench, a bin,
bollards, a street light and a sign. Deterministic: running it again gives the same bytes.

    python scripts/make_demo_scan.py            # writes src/dynmap/data/demo_scan.bin
    python scripts/make_demo_scan.py --out X    # somewhere else
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dynmap.sim.demo import DEMO_SEED, write_demo_scan

DEFAULT = Path(__file__).resolve().parents[1] / "src" / "dynmap" / "data" / "demo_scan.bin"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT, help="output .bin path")
    ap.add_argument("--seed", type=int, default=DEMO_SEED)
    args = ap.parse_args()
    scan = write_demo_scan(args.out, args.seed)
    size = args.out.stat().st_size
    print(f"wrote {args.out} ({scan.num_points} points, {size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
