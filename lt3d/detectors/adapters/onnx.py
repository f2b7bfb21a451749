"""ONNX Runtime backend of the model contract (:mod:`.contract`, ``format = "onnx"``).

The model must have one float input of rank 4 (NCHW, 3 channels; the spec's ``input.name`` picks
one when there are several) and the three outputs the spec names. Both are checked when the
model is loaded, before any image is read; each output's shape is checked on every call
(:func:`lt3d.detectors.adapters.core.decode`). Runs on the CPU execution provider with
``threads`` intra-op threads (0: ONNX Runtime's default), sequential execution.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lt3d.detectors.adapters.contract import ModelSpec
from lt3d.detectors.adapters.core import Backend, split_batch
from lt3d.errors import InputError


def onnx_backend(spec: ModelSpec, threads: int = 0) -> Backend:
    """An ONNX Runtime session as a backend (module docstring)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(0, threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    file = str(spec.model_path)
    try:
        sess = ort.InferenceSession(file, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise InputError(f"cannot load the ONNX model: {exc}", file=file, field="model") from None
    inputs = sess.get_inputs()
    want = spec.data.input.name
    if want:
        match = [i for i in inputs if i.name == want]
        if not match:
            raise InputError(f"no input named {want!r}; the model has "
                             f"{[i.name for i in inputs]}", file=file, field="input.name")
        inp = match[0]
    elif len(inputs) == 1:
        inp = inputs[0]
    else:
        raise InputError(f"the model has {len(inputs)} inputs {[i.name for i in inputs]}; "
                         "name one in input.name", file=file, field="input.name")
    if inp.type != "tensor(float)" or len(inp.shape) != 4 or (
            isinstance(inp.shape[1], int) and inp.shape[1] != 3):
        raise InputError(f"expected a float32 (B, 3, H, W) input, got {inp.type} "
                         f"{inp.shape}", file=file, field="input")
    _check_fixed_dims(spec, inp.shape, file)
    names = [o.name for o in sess.get_outputs()]
    out = spec.data.output
    fetch = [out.boxes, out.scores, out.labels]
    for key, name in zip(("boxes", "scores", "labels"), fetch, strict=True):
        if name not in names:
            raise InputError(f"the model has no output {name!r}; its outputs are {names}",
                             file=file, field=f"output.{key}")

    fixed = inp.shape[0] if isinstance(inp.shape[0], int) and inp.shape[0] > 0 else 0

    def run(x: np.ndarray) -> list[tuple[Any, Any, Any]]:
        n = x.shape[0]
        if fixed and n < fixed:  # a fixed-batch model: pad the last batch, drop the padding
            x = np.concatenate([x, np.zeros((fixed - n, *x.shape[1:]), x.dtype)])
        try:
            b, s, lab = sess.run(fetch, {inp.name: x})
        except Exception as exc:  # onnxruntime's own exception types
            raise InputError(f"the ONNX model failed on a batch of shape {x.shape}: {exc}",
                             file=file, field="model") from None
        return split_batch(spec, (b, s, lab), x.shape[0])[:n]

    return run


def _check_fixed_dims(spec: ModelSpec, shape: list[Any], file: str) -> None:
    """A model with a fixed batch or image size must agree with the spec."""
    c = spec.data.input
    for axis, want, what in ((0, c.batch, "input.batch"), (2, c.height, "input.height"),
                             (3, c.width, "input.width")):
        dim = shape[axis]
        if isinstance(dim, int) and dim > 0 and want and dim != want:
            raise InputError(f"the model's input has {dim} on axis {axis}, the spec says "
                             f"{want}", file=file, field=what)
