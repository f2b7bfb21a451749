"""SIGKILL at seeded points of every stage, then re-runs: the final bytes of an uninterrupted run.

A driver process (a fresh interpreter, so that forking it is safe) runs the benchmark of a tiny
config in forked children. First one uninterrupted run, tracing every fault point it passes
(:mod:`lt3d.io.faults`: each write's rename, each folder's commit, each registry commit, each
synthetic sensor file). Then, from a seeded choice of those points, ``PER_STAGE`` in each stage
(one of each kind the stage has first),
in the order of the cold run: a run killed with SIGKILL at the first point, a re-run killed at
the next one, and so on; a re-run that no longer passes its point (its work was already done)
completes, and the points left start again on a fresh store. Every chain ends with a complete
run, whose artifacts must equal the uninterrupted run's, byte for byte.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from lt3d.io.store import Store
from lt3d.pipeline.maintenance import collect, scan

from .world import TINY_TOML, artifact_digests

pytestmark = pytest.mark.xdist_group("concurrency")

SEED = 20261218
PER_STAGE = 3
STAGES = ("ingest", "detect", "calibrate", "fuse", "evaluate", "ablate", "report")

DRIVER = textwrap.dedent("""
    import json, os, random, sys, traceback
    from pathlib import Path

    from lt3d.config import parse_config
    from lt3d.io import faults
    from lt3d.io.store import Store
    from lt3d.pipeline.benchmark import run_benchmark

    config, work, seed, per_stage = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), \\
        int(sys.argv[4])
    stages = sys.argv[5].split(",")
    cfg = parse_config(config.read_text(), str(config))

    def run(store, kill=None, trace=None):
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                faults.arm(kill_match=kill, trace=trace, root=store)
                run_benchmark(cfg, Store(store))
            except BaseException:
                traceback.print_exc()
                code = 1
            os._exit(code)
        return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])

    ref = work / "ref"
    trace = work / "trace.tsv"
    assert run(ref, trace=trace) == 0
    points = [line.rstrip("\\n").split("\\t") for line in trace.read_text().splitlines()]
    rng = random.Random(seed)
    targets = []
    for stage in stages:
        cands = [p for p in points if p[1].split(":")[0] == stage]
        # one point of each kind the stage has (write, commit, registry, synth), then any
        picked = [rng.choice([p for p in cands if p[2] == label])
                  for label in sorted({p[2] for p in cands})][:per_stage]
        rest = [p for p in cands if p not in picked]
        picked += rng.sample(rest, min(per_stage - len(picked), len(rest)))
        targets += picked
    targets.sort(key=lambda p: int(p[0]))
    segments, i = [], 0
    while i < len(targets):
        store = work / f"chain{len(segments)}"
        kills, missed = [], []
        while i < len(targets):
            t = targets[i]
            i += 1
            rc = run(store, kill=(t[1], t[2], t[3], int(t[4])))
            if rc == -9:
                kills.append(t)
                continue
            assert rc == 0, rc
            missed.append(t)
            break
        else:
            assert run(store) == 0  # the re-run after the last kill
        segments.append({"store": str(store), "kills": kills, "missed": missed})
    print(json.dumps({"ref": str(ref), "points": len(points), "targets": len(targets),
                      "segments": segments}))
""")


def test_sigkill_at_seeded_points_of_every_stage_then_rerun_gives_the_same_bytes(
        tmp_path: Path) -> None:
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_TOML)
    proc = subprocess.run(
        [sys.executable, "-c", DRIVER, str(config), str(tmp_path), str(SEED), str(PER_STAGE),
         ",".join(STAGES)], capture_output=True, text=True, timeout=1200, check=False,
        env={**__import__("os").environ, "LT3D_LOG_LEVEL": "ERROR"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-6000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    kills = [k for s in out["segments"] for k in s["kills"]]
    assert len(kills) >= 20, out
    assert {k[1].split(":")[0] for k in kills} == set(STAGES), out  # every stage was hit
    labels = {k[2] for k in kills}
    assert {"write", "commit"} <= labels, labels

    ref = Path(out["ref"])
    want = artifact_digests(ref)
    for seg in out["segments"]:
        store = Path(seg["store"])
        assert artifact_digests(store) == want, seg
        assert sorted((store / "ablation").glob("*.json")) != []
        assert [p.name for p in sorted((store / "ablation").iterdir())
                if not p.name.startswith(".")] == [
            p.name for p in sorted((ref / "ablation").iterdir())]
        assert [f for f in scan(Store(store), deep=True) if f.kind == "damaged"] == []
        collect(Store(store))  # what a killed writer left behind goes with `lt3d gc`
        assert scan(Store(store), deep=True) == []
