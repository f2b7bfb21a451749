"""How long ``lt3d.synth.generate`` takes: the default world and a tiny one.

The tests check what the worlds contain; their time is measured here (median of
``--repeats``, each into a fresh temporary folder) against the targets the tests used to
assert: the default world (10 scenes x 20 samples, seed 0) within 60 s, a tiny world
(1 scene x 2 samples) within 15 s. Exits 1 when a median is over its target.

    flock /tmp/lt3d-bench.lock .venv/bin/python bench/synth_time.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from lt3d.synth import generate

WORLDS = {  # name: (generate() arguments, target seconds)
    "default (10 x 20, seed 0)": ({}, 60.0),
    "tiny (1 x 2, seed 7)": ({"scenes": 1, "samples_per_scene": 2, "seed": 7}, 15.0),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"{'world':28s} {'median s':>9s} {'min':>7s} {'max':>7s} {'target':>7s}")
    over = False
    for name, (kwargs, target) in WORLDS.items():
        secs = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix="lt3d-synth-") as tmp:
                t0 = time.perf_counter()
                generate(Path(tmp) / "world", **kwargs)
                secs.append(time.perf_counter() - t0)
        med = statistics.median(secs)
        over |= med > target
        print(f"{name:28s} {med:9.2f} {min(secs):7.2f} {max(secs):7.2f} {target:7.0f}"
              f"  {'OK' if med <= target else 'SLOW'}")
    if over:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
