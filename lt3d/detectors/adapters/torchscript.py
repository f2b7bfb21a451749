"""TorchScript backend of the model contract (:mod:`.contract`, ``format = "torchscript"``).

The file is a ``torch.jit.save``'d module (``torch.jit.script`` or ``torch.jit.trace``), loaded
with ``torch.jit.load`` on the CPU (a TorchScript archive holds code and tensors, no pickled
Python objects). Its ``forward`` takes the float32 ``(B, 3, H, W)`` batch and returns either a
dict with the spec's output names as keys or a tuple/list ``(boxes, scores, labels)``; with
``batched = false`` it gets one image ``(1, 3, H, W)`` per call. Runs under
``torch.inference_mode`` with ``threads`` intra-op threads (0: torch's default).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from lt3d.detectors.adapters.contract import ModelSpec
from lt3d.detectors.adapters.core import Backend, split_batch
from lt3d.errors import InputError


def torchscript_backend(spec: ModelSpec, threads: int = 0) -> Backend:
    """A TorchScript module as a backend (module docstring)."""
    import torch

    if threads > 0:
        torch.set_num_threads(threads)
    file = str(spec.model_path)
    try:
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; it still loads
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(file, map_location="cpu")  # type: ignore[no-untyped-call]
    except Exception as exc:  # torch raises RuntimeError and its own types
        raise InputError(f"cannot load the TorchScript model: {exc}", file=file,
                         field="model") from None
    module.eval()
    out = spec.data.output

    def pick(res: Any) -> tuple[Any, Any, Any]:
        if isinstance(res, dict):
            vals = []
            for key, name in (("boxes", out.boxes), ("scores", out.scores),
                              ("labels", out.labels)):
                if name not in res:
                    raise InputError(f"the model's output dict has no key {name!r}; it has "
                                     f"{sorted(res)}", file=file, field=f"output.{key}")
                vals.append(res[name])
            return vals[0], vals[1], vals[2]
        if isinstance(res, tuple | list) and len(res) == 3:
            return res[0], res[1], res[2]
        raise InputError("the model's output does not follow the contract: expected a dict "
                         "or a (boxes, scores, labels) tuple, got "
                         f"{type(res).__name__}", file=file, field="output")

    def numpy(t: Any) -> Any:
        return t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)

    def run(x: np.ndarray) -> list[tuple[Any, Any, Any]]:
        with torch.inference_mode():
            try:
                res = module(torch.from_numpy(x))
            except Exception as exc:
                raise InputError(f"the TorchScript model failed on a batch of shape "
                                 f"{x.shape}: {exc}", file=file, field="model") from None
            b, s, lab = (numpy(t) for t in pick(res))
        return split_batch(spec, (b, s, lab), x.shape[0])

    return run
