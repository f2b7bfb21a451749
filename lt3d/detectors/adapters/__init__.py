"""Adapters for the users' own 2D detectors: ONNX Runtime, TorchScript, torchvision state dicts.

Each model comes with a TOML model spec (:mod:`.contract`: pre-processing, outputs, box format)
and a class map (:mod:`.classmap`: model labels -> taxonomy classes). ``lt3d detect onnx-2d
--model SPEC.toml`` (or ``torchscript-2d``, ``torchvision-2d``) runs one over a split into the
detection cache; the model file's SHA-256, the spec and the class map are in the cache key.
Nothing here imports torch or onnxruntime until a model is loaded.
"""
