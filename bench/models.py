"""Speed of lt3d's learned models on this machine's CPU (issue 12, Speed).

Measures, in one run:

* the machine's dense float32 matmul peak with torch (2048^2 matmuls, best of several, at the
  thread count of the run);
* centernet-2d at its shipped config: FLOPs per image (torch.utils.flop_counter.FlopCounterMode
  on one forward pass: convolutions and matmuls, 2 FLOPs per multiply-add), inference images/s
  (batch 8, under inference_mode: the trained module in torch eager, and the detector's path,
  BatchNorm folded and channels-last), the fraction of the matmul peak it reaches, the
  end-to-end detector images/s (JPEG decode + resize + forward + decode), and the training time
  (seconds per step at the shipped batch size; the shipped checkpoint's recorded wall time when
  there is one);
* the same network exported to ONNX (TorchScript-based exporter) run by ONNX Runtime on the
  same batch: images/s and the largest output difference from torch eager (must be < 1e-4);
* centerpoint-lt3d (MODELS-LIDAR's model, when it is importable): FLOPs per sample, samples/s
  (batch 4) and the fraction of the peak, on frames of a small synthetic world.

Usage::

    .venv/bin/python bench/models.py [--threads 2] [--out bench/models_results.json]

The numbers depend on the load of the machine: the run records ``os.getloadavg()``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]


def best_time(fn: Callable[[], Any], *, repeat: int = 5, min_time: float = 0.5) -> float:
    """Best seconds per call of ``fn`` over ``repeat`` rounds of at least ``min_time`` each."""
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time:
                break
        best = min(best, dt / n)
    return best


def matmul_peak(n: int = 2048) -> float:
    """Dense float32 matmul GFLOP/s (2 n^3 per product)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    t = best_time(lambda: torch.matmul(a, b, out=out))
    return 2 * n**3 / t / 1e9


def flops_of(fn: Callable[[], Any]) -> int:
    """FLOPs torch counts for one call (convolutions, matmuls; 2 per multiply-add)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def world(tmp: Path) -> Any:
    """A small synthetic world (seed 7, not the demo's) ingested into a store in ``tmp``."""
    from lt3d.io.ingest.nuscenes import ingest_nuscenes
    from lt3d.io.store import Store
    from lt3d.synth import generate

    summary = generate(tmp / "world", scenes=2, samples_per_scene=4, seed=7)
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="bench")
    return Store(tmp / "store").open_dataset("bench")


def bench_2d(ds: Any, peak: float, threads: int) -> dict[str, Any]:
    from lt3d.detectors.learned2d import scene_images
    from lt3d.detectors.scene import load_scene
    from lt3d.models import centernet2d as cn

    cfg = cn.load_centernet_config("centernet-2d")
    shipped = ROOT / "lt3d" / "models" / "weights" / "centernet-2d"
    card = None
    if (shipped / "card.json").exists():
        det, card = cn.load_detector(shipped, threads=threads)
        model, cfg = det.model, det.cfg
        weights = "shipped checkpoint"
    else:
        torch.manual_seed(0)
        model = cn.build_model(cfg).eval()
        det = cn.Detector(model, cfg, threads=threads)
        weights = "random init (no shipped checkpoint)"
    scene = ds.read("scenes").column("scene_token")[0].as_py()
    images = [img for _, img in scene_images(load_scene(ds, scene), ds.dataroot)][:8]
    while len(images) < 8:
        images = images + images[: 8 - len(images)]
    x = cn.to_tensor([cn.resize_bgr(im, cfg) for im in images], cfg)
    b = x.shape[0]
    model = model.eval()
    with torch.inference_mode():
        flops = flops_of(lambda: model(x[:1]))
        t_eager = best_time(lambda: model(x))
        ref = [t.numpy() for t in model(x)]
        t_det = best_time(lambda: det.raw(x))  # BatchNorm folded, channels-last
    ips, ips_det = b / t_eager, b / t_det
    t_e2e = best_time(lambda: det.detect(images), repeat=3)
    out: dict[str, Any] = {
        "config": "centernet-2d (lt3d/models/data/centernet-2d.toml)", "weights": weights,
        "input": [cfg.input.width, cfg.input.height], "batch": b,
        "gflops_per_image": flops / 1e9,
        "torch_eager_images_per_s": ips, "torch_eager_gflops_per_s": flops * ips / 1e9,
        "torch_eager_fraction_of_matmul_peak": flops * ips / 1e9 / peak,
        "detector_forward_images_per_s": ips_det,
        "fraction_of_matmul_peak": flops * ips_det / 1e9 / peak,
        "detector_images_per_s_end_to_end": b / t_e2e,
    }
    # ONNX Runtime on the same network
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "centernet2d.onnx")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(model, (x,), path, dynamo=False, input_names=["images"],
                              output_names=["heatmap", "size", "offset"],
                              dynamic_axes={"images": {0: "b"}}, opset_version=17)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        xn = x.numpy()
        got = sess.run(None, {"images": xn})
        t_ort = best_time(lambda: sess.run(None, {"images": xn}))
    diff = max(float(np.max(np.abs(g - r))) for g, r in zip(got, ref, strict=True))
    out.update({"onnxruntime_images_per_s": b / t_ort,
                "onnxruntime_fraction_of_matmul_peak": flops * (b / t_ort) / 1e9 / peak,
                "onnxruntime_vs_eager_max_abs_diff": diff,
                "onnxruntime_within_1e-4": diff < 1e-4,
                "onnxruntime_speedup_over_eager": t_eager / t_ort,
                "onnxruntime_speedup_over_detector_forward": t_det / t_ort})
    # training: seconds per optimiser step at the shipped batch size
    from lt3d.models.training import make_optimizer

    train_model = cn.build_model(cfg)
    opt, sched = make_optimizer(train_model, cfg.train, 100)
    bs = cfg.train.batch_size
    samples = [cn.Sample("s", cn.resize_bgr(im, cfg), np.array([[10.0, 10.0, 60.0, 50.0]]),
                         np.array([0])) for im in (images * 2)[:bs]]
    batch = next(cn.batches(samples, cfg, 0, 0, len(cn.classes_of(cfg))))

    def step() -> None:
        loss = cn.losses(train_model, batch, cfg)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()

    t_step = best_time(step, repeat=3, min_time=1.0)
    out["train_seconds_per_step"] = t_step
    out["train_images_per_s"] = bs / t_step
    if card is not None:
        extra = card.extra
        out["shipped_training"] = {
            "command": card.command, "epochs": card.epochs, "steps": extra.get("steps"),
            "images": extra.get("train_images"), "recorded_seconds": extra.get("train_seconds"),
            "threads": extra.get("threads"),
            "projected_seconds_here": (extra.get("steps") or 0) * t_step}
    return out


def bench_lidar(ds: Any, peak: float, threads: int) -> dict[str, Any]:
    try:
        from lt3d.models import centerpoint as cp
        from lt3d.models.config import load_config
        from lt3d.models.lidar_data import load_frames, split_samples
    except ImportError as exc:  # MODELS-LIDAR's model not there
        return {"skipped": f"centerpoint not importable: {exc}"}
    shipped = ROOT / "lt3d" / "models" / "weights" / "centerpoint-lt3d"
    if (shipped / "card.json").exists():
        from lt3d.models.centerpoint_io import load_model

        model = load_model(shipped)
        weights = "shipped checkpoint"
    else:
        torch.manual_seed(0)
        model = cp.build(load_config("centerpoint-lt3d", cp.CenterPointConfig))
        weights = "random init (no shipped checkpoint)"
    model.eval()
    cfg = model.cfg
    frames = load_frames(ds, split_samples(ds, "mini_train"), sweeps=cfg.input.sweeps)[:4]
    batch = cp.collate([(f.points, f.boxes, f.labels) for f in frames], cfg, model.hm,
                       with_targets=False)
    one = cp.collate([(f.points, f.boxes, f.labels) for f in frames[:1]], cfg, model.hm,
                     with_targets=False)
    with torch.inference_mode():
        flops = flops_of(lambda: model(one.pillars, one.mask, one.index, one.size))
        t_fwd = best_time(lambda: model(batch.pillars, batch.mask, batch.index, batch.size),
                          repeat=3)
    t_pred = best_time(lambda: cp.predict(model, frames, batch_size=len(frames)), repeat=3)
    sps = len(frames) / t_fwd
    return {"config": "centerpoint-lt3d", "weights": weights, "batch": len(frames),
            "points_per_sample": float(np.mean([len(f.points) for f in frames])),
            "gflops_per_sample": flops / 1e9, "forward_samples_per_s": sps,
            "forward_gflops_per_s": flops * sps / 1e9,
            "fraction_of_matmul_peak": flops * sps / 1e9 / peak,
            "predict_samples_per_s": len(frames) / t_pred}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "models_results.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    # the machine is shared: the best of three measurements (the least disturbed one)
    peaks = [matmul_peak() for _ in range(3)]
    peak = max(peaks)
    with tempfile.TemporaryDirectory() as tmp:
        ds = world(Path(tmp))
        res_2d = bench_2d(ds, peak, args.threads)
        res_lidar = bench_lidar(ds, peak, args.threads)
    peak_after = matmul_peak()
    result = {
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(), "threads": args.threads,
                    "torch": torch.__version__,
                    "load_average_before": load_before, "load_average_after": os.getloadavg(),
                    "note": "shared machine: other jobs ran at the same time (see the load)"},
        "matmul_peak_gflops_per_s": peak, "matmul_peak_runs_gflops_per_s": peaks,
        "matmul_peak_after_gflops_per_s": peak_after,
        "centernet_2d": res_2d, "centerpoint_lt3d": res_lidar,
        "targets": {"inference_fraction_of_peak_>=_0.25": {
            "centernet_2d": res_2d["fraction_of_matmul_peak"] >= 0.25,
            "centerpoint_lt3d": res_lidar.get("fraction_of_matmul_peak", 0.0) >= 0.25},
            "onnxruntime_>=_torch_eager": res_2d["onnxruntime_speedup_over_eager"] >= 1.0},
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
