"""Bad input, end to end: exit status 2, a message naming file/record/field, no traceback, and
nothing written (issue 11, "Reliability").

Every case runs the real command line in a subprocess (``python -m lt3d ...``) against a small
store built once for the module, and compares the SHA-256 of every file under the store (and the
set of paths) before and after. Cases that damage the store work on a copy.

Read-only store: ``chmod -R a-w`` does not stop root (CI runs as root). When the store stays
writable (``os.access``), the command runs under ``setpriv`` without ``CAP_DAC_OVERRIDE`` (so
root obeys the file modes), and the case is skipped if that is not possible. A second case
simulates a read-only file system in the CLI process itself (every write under the store raises
``EROFS``, as the kernel would), and others exercise the generic ``OSError`` exit with errors
root cannot bypass (a file where a folder is expected) or simulate (``ENOSPC`` from the Parquet
writer).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from .lt3d.pipeline.world import TINY_TOML

DATASET = "nuscenes-v1.0-mini"

# Prepended to `python -c`: simulate a read-only file system under $LT3D_RO_ROOT (EROFS on every
# write, EEXIST for an existing folder, as Linux reports them), then run `python -m lt3d`.
_READ_ONLY = r"""
import builtins, errno, io, os, runpy, sys
root = os.path.realpath(os.environ["LT3D_RO_ROOT"])
def inside(p):
    try:
        p = os.path.realpath(os.fsdecode(p))
    except TypeError:
        return False
    return p == root or p.startswith(root + os.sep)
def deny(p):
    raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fsdecode(p))
def guard(fn, check):
    def wrapped(*a, **k):
        if check(*a, **k):
            deny(a[0])
        return fn(*a, **k)
    return wrapped
_mkdir = os.mkdir
def mkdir(p, *a, **k):
    if inside(p):
        if os.path.exists(p):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), os.fsdecode(p))
        deny(p)
    return _mkdir(p, *a, **k)
os.mkdir = mkdir
_w = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
os.open = guard(os.open, lambda p, flags, *a, **k: inside(p) and flags & _w)
def _mode(p, mode="r", *a, **k):
    return not isinstance(p, int) and inside(p) and any(c in str(mode) for c in "wax+")
builtins.open = io.open = guard(io.open, _mode)
for name in ("replace", "rename", "unlink", "remove", "rmdir"):
    setattr(os, name, guard(getattr(os, name), lambda p, *a, **k: inside(p)))
sys.argv = ["lt3d", *sys.argv[1:]]
runpy.run_module("lt3d", run_name="__main__", alter_sys=True)
"""

# Prepended to `python -c`: the Parquet writer fails with ENOSPC (a full disk).
_DISK_FULL = r"""
import errno, os, runpy, sys
import pyarrow.parquet as pq
def full(table, where, *a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fsdecode(where))
pq.write_table = full
sys.argv = ["lt3d", *sys.argv[1:]]
runpy.run_module("lt3d", run_name="__main__", alter_sys=True)
"""


@dataclass
class World:
    """The module's store and what lives in it."""

    root: Path
    src: Path
    store: Path
    lidar: str  # sim-lidar on mini_val
    camera: str  # sim-camera-2d on mini_val
    submission: Path  # the lidar entry exported as a nuScenes submission
    val: list[str] = field(default_factory=list)  # mini_val sample tokens


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.stage import export_detections
    from lt3d.detectors.run import run_detector
    from lt3d.io.ingest.nuscenes import ingest_nuscenes
    from lt3d.synth import generate

    root = tmp_path_factory.mktemp("bad_input")
    src = root / "src"
    generate(src, scenes=4, samples_per_scene=3, seed=0)
    store = root / "store"
    ingest_nuscenes(src, "v1.0-mini", store)
    lidar = run_detector("sim-lidar", DATASET, "mini_val", store).key
    camera = run_detector("sim-camera-2d", DATASET, "mini_val", store).key
    submission = export_detections(DetectionCache(store), lidar, "nusc", root / "sub.json")
    val = list(json.loads(submission.read_text())["results"])
    return World(root, src, store, lidar, camera, submission, val)


def snapshot(root: Path) -> dict[str, str]:
    """Every path under ``root``: SHA-256 of each file, ``dir`` for folders."""
    out: dict[str, str] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = f"link:{os.readlink(p)}"
        elif p.is_dir():
            out[rel + "/"] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


_EMPTY = hashlib.sha256(b"").hexdigest()


def assert_unchanged(store: Path, before: dict[str, str]) -> None:
    """The store's files and paths are as ``before``.

    One allowance: an empty advisory lock file (``.locks/<kind>/<key>.lock``, with its folders)
    that a command took before it found the bad input. Lock files are kept by design (the
    kernel's ``flock`` is the lock; the file is only its handle) and hold no data.
    """
    after = snapshot(store)
    added = {k: v for k, v in after.items() if k not in before}
    lock_handles = {k for k, v in added.items()
                    if k.startswith(".locks/")
                    and ((v == _EMPTY and k.endswith(".lock")) or v == "dir")}
    after = {k: v for k, v in after.items() if k not in lock_handles}
    assert after == before, "the store changed"


def copy_store(world: World, dest: Path) -> Path:
    shutil.copytree(world.store, dest, symlinks=True)
    return dest


def run_cli(args: list[Any], cwd: Path, *, prelude: str | None = None,
            env: dict[str, str] | None = None,
            wrapper: list[str] | None = None) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-c", prelude] if prelude else [sys.executable, "-m", "lt3d"]
    cmd = [*(wrapper or []), *cmd]
    full_env = {**os.environ, "COLUMNS": "400", "LT3D_LOG_LEVEL": "WARNING", **(env or {})}
    return subprocess.run(cmd + [str(a) for a in args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=full_env)


@dataclass
class Case:
    """One bad input: the command, what the message must name, the store it must not change."""

    args: list[Any]
    names: list[str]
    store: Path
    prelude: str | None = None
    env: dict[str, str] = field(default_factory=dict)
    untouched: list[Path] = field(default_factory=list)  # folders outside the store, unchanged
    wrapper: list[str] = field(default_factory=list)  # a command the CLI runs under
    after: Callable[[], None] | None = None


def _store_opts(store: Path) -> list[Any]:
    return ["--dataset", DATASET, "--store", store]


# -- the cases -----------------------------------------------------------------------------
def case_eval_into_user_folder(w: World, tmp: Path) -> Case:
    """1: --out DIR holding someone's files (no metrics_summary.json) is refused, not replaced."""
    user = tmp / "thesis"
    user.mkdir()
    (user / "chapter1.tex").write_text("my work\n")
    return Case(["evaluate", w.lidar, *_store_opts(w.store), "--split", "mini_val", "--out", user],
                [str(user), "--out", "metrics_summary.json"], w.store, untouched=[user])


def case_eval_out_is_a_file(w: World, tmp: Path) -> Case:
    """2: --out EXISTING_FILE."""
    f = tmp / "results.txt"
    f.write_text("keep me\n")
    return Case(["evaluate", w.lidar, *_store_opts(w.store), "--split", "mini_val", "--out", f],
                [str(f), "--out", "got a file"], w.store, untouched=[tmp])


def case_detect_bad_set(w: World, tmp: Path) -> Case:
    """3: --set recall=lots: checked against the profile before anything is written."""
    return Case(["detect", "sim-lidar", *_store_opts(w.store), "--split", "mini_train",
                 "--set", "recall=lots"],
                ["sim-lidar", "'--set recall'", "a number in [0, 1]", "'lots'"], w.store)


def case_export_to_a_folder(w: World, tmp: Path) -> Case:
    """4: detections export KEY --out EXISTING_DIR."""
    d = tmp / "exports"
    d.mkdir()
    return Case(["detections", "export", w.lidar, "--out", d, "--store", w.store],
                [str(d), "--out", "directory"], w.store, untouched=[d])


def case_truncated_part(w: World, tmp: Path) -> Case:
    """5: a truncated part.parquet in the cache, read by `evaluate KEY`."""
    store = copy_store(w, tmp / "store")
    part = next((store / "detections" / w.lidar).glob("scene=*/part.parquet"))
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    return Case(["evaluate", w.lidar, *_store_opts(store), "--split", "mini_val",
                 "--out", tmp / "ev"],
                [str(part)], store, after=lambda: _absent(tmp / "ev"))


def case_truncated_dataset_table(w: World, tmp: Path) -> Case:
    """5: a truncated table of the dataset (read by the Parquet layer's own error)."""
    store = copy_store(w, tmp / "store")
    table = store / "datasets" / DATASET / "annotations.parquet"
    data = table.read_bytes()
    table.write_bytes(data[: len(data) // 2])
    return Case(["evaluate", w.lidar, *_store_opts(store), "--split", "mini_val",
                 "--out", tmp / "ev"],
                [str(table), "cannot read the Parquet file", "truncated or damaged",
                 "lt3d check --deep"], store, after=lambda: _absent(tmp / "ev"))


def _tables_copy(w: World, tmp: Path) -> Path:
    root = tmp / "dataroot"
    shutil.copytree(w.src / "v1.0-mini", root / "v1.0-mini")
    return root


def case_ingest_truncated(w: World, tmp: Path) -> Case:
    """6: sample_annotation.json cut after a record's comma ([{...},{...},)."""
    root = _tables_copy(w, tmp)
    path = root / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    text = "[\n" + ",\n".join(json.dumps(r) for r in rows[:2]) + ",\n"
    path.write_text(text)
    return Case(["ingest", "nuscenes", root, "--version", "v1.0-mini", "--store", w.store,
                 "--name", "truncated"],
                [str(path), "truncated", f"byte {len(text) - 2}"], w.store)


def case_ingest_trailing_garbage(w: World, tmp: Path) -> Case:
    """6: sample_annotation.json with garbage after the closing bracket."""
    root = _tables_copy(w, tmp)
    path = root / "v1.0-mini" / "sample_annotation.json"
    text = path.read_text().rstrip()
    path.write_text(text + "garbage")
    return Case(["ingest", "nuscenes", root, "--version", "v1.0-mini", "--store", w.store,
                 "--name", "garbage"],
                [str(path), "malformed JSON", f"character {len(text)}", "Extra data"], w.store)


def _mismatched_submission(w: World, tmp: Path) -> tuple[Path, str]:
    doc = json.loads(w.submission.read_text())
    key = next(k for k in w.val[1:] if len(doc["results"][k]) > 2)
    doc["results"][key][2]["sample_token"] = w.val[0]
    path = tmp / "submission.json"
    path.write_text(json.dumps(doc))
    return path, key


def case_eval_sample_token(w: World, tmp: Path) -> Case:
    """7: a box whose sample_token is not its results key (evaluation's reader)."""
    path, key = _mismatched_submission(w, tmp)
    return Case(["evaluate", path, *_store_opts(w.store), "--split", "mini_val", "--preset",
                 "lt3d", "--out", tmp / "ev"],
                [str(path), f"record {key}[2]", "'sample_token'", w.val[0]], w.store,
                after=lambda: _absent(tmp / "ev"))


def case_import_sample_token(w: World, tmp: Path) -> Case:
    """7: the same file through `detections import nusc`."""
    path, key = _mismatched_submission(w, tmp)
    return Case(["detections", "import", "nusc", path, *_store_opts(w.store), "--split",
                 "mini_val", "--name", "mine"],
                [str(path), f"record {key}[2]", "'sample_token'", w.val[0]], w.store)


def case_fuse_other_split(w: World, tmp: Path) -> Case:
    """8: fuse on mini_train with entries computed on mini_val."""
    return Case(["fuse", "mmlf", *_store_opts(w.store), "--split", "mini_train",
                 "--lidar", w.lidar, "--camera", w.camera],
                [f"record {w.lidar}", "'split'", "'mini_train'", "'mini_val'"], w.store)


def case_fuse_chmod_read_only(w: World, tmp: Path) -> Case:
    """9: fuse on a store made read-only with chmod -R a-w (skipped where that cannot bind)."""
    store = copy_store(w, tmp / "store")
    for p in [store, *store.rglob("*")]:
        mode = p.lstat().st_mode
        if not stat.S_ISLNK(mode):
            p.chmod(stat.S_IMODE(mode) & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    wrapper = [] if not os.access(store, os.W_OK) else _without_dac_override(store)
    if wrapper is None:
        _writable(store)
        pytest.skip("chmod a-w does not bind this user (root without setpriv): see the "
                    "simulated EROFS case")
    return Case(["fuse", "mmlf", *_store_opts(store), "--split", "mini_val",
                 "--lidar", w.lidar, "--camera", w.camera],
                [str(store), "Permission denied"], store, wrapper=wrapper)


def case_benchmark_chmod_read_only(w: World, tmp: Path) -> Case:
    """9: a benchmark on a store made read-only (the run cannot even be registered)."""
    case = case_fuse_chmod_read_only(w, tmp)
    config = tmp / "tiny.toml"
    config.write_text(TINY_TOML)
    return Case(["benchmark", config, "--store", case.store, "--no-prefect"],
                [str(case.store), "Permission denied"], case.store, wrapper=case.wrapper)




def _without_dac_override(store: Path) -> list[str] | None:
    """For root: a ``setpriv`` prefix dropping the capability that ignores file modes.

    Returns None when there is no ``setpriv`` or the store stays writable under it.
    """
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    wrapper = [setpriv, "--bounding-set=-dac_override,-dac_read_search"]
    probe = subprocess.run([*wrapper, sys.executable, "-c",
                            "import os, sys; sys.exit(os.access(sys.argv[1], os.W_OK))",
                            str(store)], capture_output=True, timeout=60)
    return wrapper if probe.returncode == 0 else None


def case_fuse_read_only_fs(w: World, tmp: Path) -> Case:
    """9: fuse on a read-only file system (simulated in the CLI process: EROFS on writes)."""
    return Case(["fuse", "mmlf", *_store_opts(w.store), "--split", "mini_val",
                 "--lidar", w.lidar, "--camera", w.camera],
                [str(w.store), "Read-only file system"], w.store, prelude=_READ_ONLY,
                env={"LT3D_RO_ROOT": str(w.store)})


def case_oserror_file_for_folder(w: World, tmp: Path) -> Case:
    """9: a real OSError that root cannot bypass: --out under a file (mkdir: EEXIST)."""
    f = tmp / "plain-file"
    f.write_text("x\n")
    return Case(["evaluate", w.lidar, *_store_opts(w.store), "--split", "mini_val",
                 "--out", f / "ev"],
                [f"error: {f}: File exists"], w.store, untouched=[tmp])


def case_oserror_disk_full(w: World, tmp: Path) -> Case:
    """9: ENOSPC while writing the evaluation (simulated in the Parquet writer)."""
    out = tmp / "ev"
    return Case(["evaluate", w.lidar, *_store_opts(w.store), "--split", "mini_val",
                 "--out", out],
                [f"error: {tmp}", "No space left on device"], w.store, prelude=_DISK_FULL,
                untouched=[tmp])


CASES: dict[str, Callable[[World, Path], Case]] = {
    "1-evaluate-into-user-folder": case_eval_into_user_folder,
    "2-evaluate-out-is-a-file": case_eval_out_is_a_file,
    "3-detect-set-bad-type": case_detect_bad_set,
    "4-export-to-a-folder": case_export_to_a_folder,
    "5-truncated-part-parquet": case_truncated_part,
    "5-truncated-dataset-table": case_truncated_dataset_table,
    "6-ingest-truncated-json": case_ingest_truncated,
    "6-ingest-trailing-garbage": case_ingest_trailing_garbage,
    "7-evaluate-sample-token-mismatch": case_eval_sample_token,
    "7-import-sample-token-mismatch": case_import_sample_token,
    "8-fuse-entries-of-another-split": case_fuse_other_split,
    "9-fuse-chmod-read-only-store": case_fuse_chmod_read_only,
    "9-benchmark-chmod-read-only-store": case_benchmark_chmod_read_only,
    "9-fuse-read-only-file-system": case_fuse_read_only_fs,
    "9-oserror-file-where-folder-expected": case_oserror_file_for_folder,
    "9-oserror-disk-full": case_oserror_disk_full,
}


def _absent(path: Path) -> None:
    assert not path.exists(), f"{path} was written"
    assert not list(path.parent.glob(f".{path.name}.*")), "a staging folder was left behind"


def _writable(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        if not p.is_symlink():
            p.chmod(stat.S_IMODE(p.lstat().st_mode) | stat.S_IWUSR)


@pytest.fixture
def case_dir(tmp_path: Path) -> Iterator[Path]:
    yield tmp_path
    if (tmp_path / "store").exists():
        _writable(tmp_path / "store")


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input(world: World, case_dir: Path, name: str) -> None:
    case = CASES[name](world, case_dir)
    before = snapshot(case.store)
    untouched = {p: snapshot(p) if p.is_dir() else p.read_bytes() for p in case.untouched}
    res = run_cli(case.args, case_dir, prelude=case.prelude, env=case.env, wrapper=case.wrapper)
    output = res.stdout + res.stderr
    text = " ".join(output.split())
    assert res.returncode == 2, output
    assert "Traceback" not in output, output
    assert text.count("error:") == 1, output
    for needle in case.names:
        assert needle in text, f"{needle!r} not in: {text}"
    assert_unchanged(case.store, before)
    for p, was in untouched.items():
        assert (snapshot(p) if p.is_dir() else p.read_bytes()) == was, f"{p} changed"
    if case.after is not None:
        case.after()


# -- what the fixes allow --------------------------------------------------------------------
def test_re_evaluation_replaces_the_whole_folder(world: World, tmp_path: Path) -> None:
    """1: evaluating into an earlier evaluation's folder leaves none of its files behind."""
    from lt3d.metrics.run import run_evaluate

    out = tmp_path / "ev"
    run_evaluate(world.lidar, DATASET, "mini_val", "lt3d", out, world.store,
                 ("distance", "visibility"))
    assert {"breakdown_distance.parquet", "breakdown_visibility.parquet"} <= {
        p.name for p in out.iterdir()}
    (out / "notes.txt").write_text("an old note\n")
    files = run_evaluate(world.lidar, DATASET, "mini_val", "lt3d", out, world.store)
    assert not [p for p in tmp_path.iterdir() if p.name != "ev"], "staging left behind"
    listed = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert listed == {"metrics_summary.json", "metrics_details.parquet",
                      "eval_detections.parquet", "eval_gt.parquet"}
    assert files is not None
    empty = tmp_path / "empty"
    empty.mkdir()
    run_evaluate(world.lidar, DATASET, "mini_val", "lt3d", empty, world.store)
    assert (empty / "metrics_summary.json").is_file()


def test_shipped_profiles_pass_their_own_checks() -> None:
    """3: every shipped profile value is valid as an override of itself."""
    from lt3d.detectors.sim import check_overrides, profiles

    for name, prof in profiles().items():
        check_overrides(name, {k: v for k, v in prof.items() if k != "version"})


@pytest.mark.parametrize(("override", "field_", "expected"), [
    ({"recall": 1.5}, "--set recall", "a number in [0, 1]"),
    ({"recall": float("nan")}, "--set recall", "a number in [0, 1]"),
    ({"few_points": 2.5}, "--set few_points", "an integer >= 0"),
    ({"score_tp": [3.0]}, "--set score_tp", "a list of 2 values"),
    ({"score_tp": [0, 1]}, "--set score_tp[0]", "a number > 0"),
    ({"confusion": {"child": ["nobody", 0.2]}}, "--set confusion.child[0]", "a class of"),
    ({"rare_fp": {"car": [["child", 2]]}}, "--set rare_fp.car[0][1]", "a number in [0, 1]"),
    ({"no_such_knob": 1}, "--set no_such_knob", "unknown parameter"),
])
def test_set_values_checked(override: dict[str, Any], field_: str, expected: str) -> None:
    from lt3d.detectors.registry import get_detector
    from lt3d.errors import InputError

    with pytest.raises(InputError) as exc:
        get_detector("sim-lidar").params(override, label="--set")
    assert exc.value.field == field_ and exc.value.record == "sim-lidar"
    assert expected in str(exc.value)


def test_export_writers_refuse_a_folder(world: World, tmp_path: Path) -> None:
    """4: the writers themselves refuse a directory, before computing anything."""
    from lt3d.detections.cache import DetectionCache
    from lt3d.detections.formats import write_coco, write_nusc
    from lt3d.detections.tables import Detections2D, Detections3D
    from lt3d.errors import InputError
    from lt3d.io.store import Store

    cache = DetectionCache(world.store)
    ds = Store(world.store).open_dataset(DATASET)
    lidar, camera = cache.detections(world.lidar), cache.detections(world.camera)
    assert isinstance(lidar, Detections3D) and isinstance(camera, Detections2D)
    writers: list[Callable[[], Path]] = [lambda: write_nusc(lidar, tmp_path, ds, "mini_val"),
                                         lambda: write_coco(camera, tmp_path, ds)]
    for write in writers:
        with pytest.raises(InputError) as exc:
            write()
        assert exc.value.file == str(tmp_path) and exc.value.field == "--out"
    assert list(tmp_path.iterdir()) == []
