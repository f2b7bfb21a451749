"""The adapters for users' 2D models: ONNX Runtime, TorchScript (and torchvision's absence).

Each test builds a small torch detector, exports it itself (torch.onnx.export with the
TorchScript-based exporter, torch.jit.script / torch.jit.trace), runs it through ``lt3d``'s
adapter over a synthetic split and checks the detections against the model's own outputs on
independently pre-processed images.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pytest
import torch
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detections.cache import DetectionCache
from lt3d.detectors.adapters.classmap import load_class_map
from lt3d.detectors.adapters.contract import load_model_spec
from lt3d.detectors.adapters.torchvision import MissingDependency, import_torchvision
from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.parquet import conform
from lt3d.io.store import Store
from lt3d.synth import generate

torch.set_num_threads(1)
N_DET = 6  # detections per image the toy model gives
N_LABELS = 4


class ToyDetector(torch.nn.Module):
    """A tiny 'detector': boxes, scores and labels from pooled conv features."""

    def __init__(self, seed: int, box_scale: float = 1.0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.conv = torch.nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.fc_box = torch.nn.Linear(8, N_DET * 4)
        self.fc_score = torch.nn.Linear(8, N_DET)
        self.fc_label = torch.nn.Linear(8, N_DET * N_LABELS)
        for p in self.parameters():
            with torch.no_grad():
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)
        self.box_scale = box_scale
        self.n_det = N_DET
        self.n_labels = N_LABELS

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = torch.relu(self.conv(x)).mean(dim=(2, 3))
        b = x.shape[0]
        boxes = torch.sigmoid(self.fc_box(f)).reshape(b, self.n_det, 4) * self.box_scale
        scores = torch.sigmoid(self.fc_score(f))
        labels = self.fc_label(f).reshape(b, self.n_det, self.n_labels).argmax(dim=2)
        return boxes, scores, labels


class DictDetector(torch.nn.Module):
    """The toy detector with dict outputs (named keys)."""

    def __init__(self, seed: int, box_scale: float) -> None:
        super().__init__()
        self.m = ToyDetector(seed, box_scale)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        boxes, scores, labels = self.m(x)
        return {"det_boxes": boxes, "det_scores": scores, "det_labels": labels}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("adapters")
    summary = generate(tmp / "world", scenes=2, samples_per_scene=1, seed=21)
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="w")
    return tmp / "store"


CLASS_MAP = """taxonomy = "nuscenes-lt3d"
source = "test"
[labels]
0 = { name = "automobile", class = "car" }
1 = { name = "pedestrian", class = "adult" }
2 = { name = "kite" }
3 = { name = "coach", class = "bus" }
"""
CLASSES = {0: "car", 1: "adult", 3: "bus"}


def _export_onnx(model: torch.nn.Module, path: Path, h: int, w: int) -> None:
    with warnings.catch_warnings():  # the TorchScript-based exporter is deprecated in torch 2.9+
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(2, 3, h, w),), str(path), dynamo=False,
                          input_names=["images"], output_names=["boxes", "scores", "labels"],
                          dynamic_axes={"images": {0: "b"}, "boxes": {0: "b"},
                                        "scores": {0: "b"}, "labels": {0: "b"}})


def _write_spec(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "classes.toml").write_text(CLASS_MAP)
    (folder / "model.toml").write_text(text)
    return folder / "model.toml"


ONNX_SPEC = """format = "onnx"
model = "model.onnx"
class_map = "classes.toml"
[input]
width = 64
height = 48
colour = "rgb"
scale = 255.0
mean = [0.4, 0.5, 0.6]
std = [0.2, 0.25, 0.3]
batch = 4
[output]
box_format = "cxcywh"
normalized = true
score_threshold = 0.0
"""


def _images(store: Path, split: str) -> list[tuple[str, np.ndarray]]:
    ds = Store(store).open_dataset("w")
    samples = ds.read("samples")
    tokens = {t for t, s in zip(samples.column("sample_token").to_pylist(),
                                samples.column("splits").to_pylist(), strict=True) if split in s}
    sensors = ds.read("sensors").to_pylist()
    out = []
    for r in sensors:
        if r["sample_token"] in tokens and r["camera_intrinsic"] is not None:
            out.append((r["sample_data_token"], cv2.imread(str(ds.dataroot / r["file_path"]))))
    return out


def _expected(model: torch.nn.Module, img: np.ndarray, *, w: int, h: int, rgb: bool,
              mean: list[float], std: list[float], fmt: str, normalized: bool,
              letterbox: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The model's own outputs on an image pre-processed here, decoded here."""
    ih, iw = img.shape[:2]
    if letterbox:
        s = min(w / iw, h / ih)
        nw, nh = round(iw * s), round(ih * s)
        px, py = (w - nw) // 2, (h - nh) // 2
        canvas = np.full((h, w, 3), 114.0, np.float32)
        canvas[py:py + nh, px:px + nw] = cv2.resize(img, (nw, nh))
        x, sx, sy = canvas, nw / iw, nh / ih
    else:
        x, sx, sy, px, py = cv2.resize(img, (w, h)).astype(np.float32), w / iw, h / ih, 0, 0
    if rgb:
        x = x[:, :, ::-1]
    x = (x / 255.0 - np.array(mean, np.float32)) / np.array(std, np.float32)
    t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32))
    with torch.no_grad():
        res = model(t)
    if isinstance(res, dict):
        res = (res["det_boxes"], res["det_scores"], res["det_labels"])
    b, s, lab = (r[0].numpy().astype(np.float64) for r in res)
    if normalized:
        b = b * np.array([w, h, w, h])
    if fmt == "cxcywh":
        b = np.column_stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2,
                             b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2])
    elif fmt == "xywh":
        b = np.column_stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]])
    b = (b - np.array([px, py, px, py])) / np.array([sx, sy, sx, sy])
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, iw)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, ih)
    keep = np.isin(lab, list(CLASSES)) & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    order = np.argsort(-s[keep], kind="stable")
    return b[keep][order], s[keep][order], [CLASSES[int(v)] for v in lab[keep][order]]


def _check_matches(table: pa.Table, model: torch.nn.Module, store: Path, split: str,
                   **pre: Any) -> int:
    conform(table, "detections_2d")
    n = 0
    for token, img in _images(store, split):
        rows = table.filter(pa.compute.equal(table.column("sample_data_token"), token))
        box, score, cls = _expected(model, img, **pre)
        got = np.column_stack([rows.column(c).to_numpy() for c in
                               ("x1_px", "y1_px", "x2_px", "y2_px")]).reshape(-1, 4)
        assert rows.column("class_name").to_pylist() == cls
        np.testing.assert_allclose(rows.column("score").to_numpy(), score, atol=1e-5)
        np.testing.assert_allclose(got, box, atol=2e-2)  # pixels of a 1600 x 900 image
        n += len(cls)
    return n


def test_onnx_adapter_matches_the_model(world: Path, tmp_path: Path) -> None:
    model = ToyDetector(0).eval()
    spec = _write_spec(tmp_path / "m", ONNX_SPEC)
    _export_onnx(model, tmp_path / "m" / "model.onnx", 48, 64)
    entry = run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    table = DetectionCache(world).open(entry.key)
    n = _check_matches(table, model, world, "mini_val", w=64, h=48, rgb=True,
                       mean=[0.4, 0.5, 0.6], std=[0.2, 0.25, 0.3], fmt="cxcywh",
                       normalized=True)
    assert n > 0  # some labels map to classes
    # the same spec and model: a cache hit; another model file: another key
    assert run_detector("onnx-2d", "w", "mini_val", world,
                        overrides={"model": str(spec)}).key == entry.key
    _export_onnx(ToyDetector(1).eval(), tmp_path / "m" / "model.onnx", 48, 64)
    assert run_detector("onnx-2d", "w", "mini_val", world,
                        overrides={"model": str(spec)}).key != entry.key


@pytest.mark.filterwarnings("ignore:`torch.jit.:DeprecationWarning")  # TorchScript is deprecated
def test_torchscript_script_and_trace_match_the_model(world: Path, tmp_path: Path) -> None:
    # scripted, dict outputs, BGR, xywh in pixels of the model input, batched
    scripted = DictDetector(2, box_scale=40.0).eval()
    torch.jit.save(torch.jit.script(scripted), str(tmp_path / "s.pt"))
    spec = _write_spec(tmp_path, """format = "torchscript"
model = "s.pt"
class_map = "classes.toml"
[input]
width = 96
height = 64
colour = "bgr"
batch = 3
[output]
boxes = "det_boxes"
scores = "det_scores"
labels = "det_labels"
box_format = "xywh"
score_threshold = 0.0
""")
    entry = run_detector("torchscript-2d", "w", "mini_train", world,
                         overrides={"model": str(spec)})
    n = _check_matches(DetectionCache(world).open(entry.key), scripted, world, "mini_train",
                       w=96, h=64, rgb=False, mean=[0, 0, 0], std=[1, 1, 1], fmt="xywh",
                       normalized=False)
    assert n > 0
    # traced, tuple outputs, letterbox, xyxy normalised, one image per call without batch axis

    class Unbatched(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.m = ToyDetector(3)

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            b, s, lab = self.m(x)
            return b[0], s[0], lab[0]

    traced_src = Unbatched().eval()
    traced = torch.jit.trace(traced_src, torch.zeros(1, 3, 64, 64))
    torch.jit.save(traced, str(tmp_path / "t.pt"))
    spec2 = tmp_path / "t.toml"
    spec2.write_text("""format = "torchscript"
model = "t.pt"
class_map = "classes.toml"
[input]
width = 64
height = 64
resize = "letterbox"
[output]
batched = false
normalized = true
score_threshold = 0.0
""")
    entry2 = run_detector("torchscript-2d", "w", "mini_train", world,
                          overrides={"model": str(spec2)})

    class Rebatched(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> Any:
            b, s, lab = traced_src(x)
            return b[None], s[None], lab[None]

    _check_matches(DetectionCache(world).open(entry2.key), Rebatched(), world, "mini_train",
                   w=64, h=64, rgb=True, mean=[0, 0, 0], std=[1, 1, 1], fmt="xyxy",
                   normalized=True, letterbox=True)


def _keys(world: Path) -> set[str]:
    """The committed cache entries, and the partial (resumable) ones holding a scene."""
    cache = DetectionCache(world)
    return {e.key for e in cache.entries()} | {k for k, n in cache.partial_keys().items() if n}


def test_onnx_outputs_off_contract(world: Path, tmp_path: Path) -> None:
    before = _keys(world)
    (tmp_path / "x").mkdir()
    _export_onnx(ToyDetector(0).eval(), tmp_path / "x" / "model.onnx", 48, 64)
    # an output name the model does not have
    spec = _write_spec(tmp_path / "x", ONNX_SPEC.replace("[output]", '[output]\nscores = "conf"'))
    with pytest.raises(InputError, match="no output 'conf'") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "output.scores" and e.value.file.endswith("model.onnx")

    # boxes of 5 numbers
    class FiveBox(ToyDetector):
        def forward(self, x: torch.Tensor) -> Any:
            b, s, lab = super().forward(x)
            return torch.cat([b, b[:, :, :1]], dim=2), s, lab

    (tmp_path / "y").mkdir()
    _export_onnx(FiveBox(0).eval(), tmp_path / "y" / "model.onnx", 48, 64)
    spec = _write_spec(tmp_path / "y", ONNX_SPEC)
    with pytest.raises(InputError, match=r"expected shape \(N, 4\)") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "output.boxes"
    # scores said to be probabilities that are not (raw logits)
    class Logits(ToyDetector):
        def forward(self, x: torch.Tensor) -> Any:
            b, _, lab = super().forward(x)
            return b, self.fc_score(torch.relu(self.conv(x)).mean(dim=(2, 3))) * 10, lab

    (tmp_path / "z").mkdir()
    _export_onnx(Logits(0).eval(), tmp_path / "z" / "model.onnx", 48, 64)
    spec = _write_spec(tmp_path / "z", ONNX_SPEC)
    with pytest.raises(InputError, match="expected probabilities") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "output.scores"
    # no batch axis while batching 4 images
    spec = _write_spec(tmp_path / "z", ONNX_SPEC.replace("normalized = true",
                                                         "normalized = true\nbatched = false"))
    with pytest.raises(InputError, match="batched = false") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "input.batch"
    # a file that is not an ONNX model
    (tmp_path / "z" / "model.onnx").write_bytes(b"\x08\x07garbage")
    spec = _write_spec(tmp_path / "z", ONNX_SPEC)
    with pytest.raises(InputError, match="cannot load the ONNX model") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "model" and e.value.file.endswith("model.onnx")
    assert _keys(world) == before  # no cache entry, no staged scene


def test_bad_class_map_spec_and_image(world: Path, tmp_path: Path) -> None:
    folder = tmp_path / "m"
    spec = _write_spec(folder, ONNX_SPEC)
    _export_onnx(ToyDetector(0).eval(), folder / "model.onnx", 48, 64)
    (folder / "classes.toml").write_text(CLASS_MAP.replace('class = "bus"', 'class = "tram"'))
    with pytest.raises(InputError, match="unknown class 'tram'") as e:
        run_detector("onnx-2d", "w", "mini_val", world, overrides={"model": str(spec)})
    assert e.value.field == "labels.3.class" and e.value.file.endswith("classes.toml")
    (folder / "classes.toml").write_text(CLASS_MAP.replace("3 = {", "three = {"))
    with pytest.raises(InputError, match="integer label") as e:
        load_class_map(folder / "classes.toml")
    assert e.value.field == "labels.three"
    (folder / "classes.toml").write_text(CLASS_MAP)
    # spec: an unknown key, a bad choice, a missing model file
    (folder / "model.toml").write_text(ONNX_SPEC.replace("[output]", "[output]\nnms = true"))
    with pytest.raises(InputError, match="unknown key") as e:
        load_model_spec(folder / "model.toml")
    assert e.value.field == "output.nms"
    (folder / "model.toml").write_text(ONNX_SPEC.replace('"cxcywh"', '"yxyx"'))
    with pytest.raises(InputError, match="one of") as e:
        load_model_spec(folder / "model.toml")
    assert e.value.field == "output.box_format"
    (folder / "model.toml").write_text(ONNX_SPEC.replace("model.onnx", "nothere.onnx"))
    with pytest.raises(InputError, match="no model file") as e:
        load_model_spec(folder / "model.toml")
    assert e.value.field == "model"
    (folder / "model.toml").write_text(ONNX_SPEC)
    # an image that cannot be decoded, in a world of its own
    summary = generate(tmp_path / "world", scenes=2, samples_per_scene=1, seed=22)
    ingest_nuscenes(tmp_path / "world", summary["version"], tmp_path / "store", name="w")
    ds = Store(tmp_path / "store").open_dataset("w")
    val = {t for t, sp in zip(ds.read("samples").column("sample_token").to_pylist(),
                              ds.read("samples").column("splits").to_pylist(), strict=True)
           if "mini_val" in sp}
    victim = next(r for r in ds.read("sensors").to_pylist()
                  if r["channel"] == "CAM_BACK" and r["sample_token"] in val)
    (ds.dataroot / victim["file_path"]).write_bytes(b"not a jpeg at all")
    with pytest.raises(InputError, match="cannot decode image") as e:
        run_detector("onnx-2d", "w", "mini_val", tmp_path / "store",
                     overrides={"model": str(spec)})
    assert e.value.record == victim["sample_data_token"] and e.value.field == "file_path"
    assert _keys(tmp_path / "store") == set()


def test_cli_detect_with_model(world: Path, tmp_path: Path) -> None:
    spec = _write_spec(tmp_path / "m", ONNX_SPEC)
    _export_onnx(ToyDetector(4).eval(), tmp_path / "m" / "model.onnx", 48, 64)
    runner = CliRunner()
    res = runner.invoke(app, ["detect", "onnx-2d", "--dataset", "w", "--split", "mini_val",
                              "--store", str(world), "--model", str(spec)])
    assert res.exit_code == 0, res.output
    assert "onnx-2d: computed" in res.output
    res = runner.invoke(app, ["detect", "onnx-2d", "--dataset", "w", "--split", "mini_val",
                              "--store", str(world)])
    assert res.exit_code == 2 and "needs a model spec" in res.output
    res = runner.invoke(app, ["detect", "onnx-2d", "--dataset", "w", "--split", "mini_val",
                              "--store", str(world), "--model", str(spec), "--set", "batch=2"])
    assert res.exit_code == 2 and "unknown parameter 'batch'" in res.output


def test_torchvision_absent_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "torchvision", None)  # import torchvision -> ImportError
    monkeypatch.delitem(sys.modules, "torchvision.models", raising=False)
    monkeypatch.delitem(sys.modules, "torchvision.models.detection", raising=False)
    with pytest.raises(MissingDependency, match="needs torchvision"):
        import_torchvision()


def test_shipped_coco_maps() -> None:
    from importlib import resources

    for name, person in (("coco-to-lt3d", 0), ("coco91-to-lt3d", 1)):
        path = Path(str(resources.files("lt3d.detectors").joinpath("data", f"{name}.toml")))
        cmap = load_class_map(path)
        assert len(cmap.names) == 80 and cmap.names[person] == "person"
        mapped = {cmap.names[k]: cmap.classes[v] for k, v in cmap.labels.items()}
        assert mapped == {"person": "adult", "bicycle": "bicycle", "car": "car",
                          "motorcycle": "motorcycle", "bus": "bus", "truck": "truck"}
        codes = cmap.codes(np.array([person, 999, -1]))
        assert cmap.classes[codes[0]] == "adult" and list(codes[1:]) == [-1, -1]
