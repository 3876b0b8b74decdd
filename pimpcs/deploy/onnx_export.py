"""The controller as float32 ONNX (dynamic batch), for ONNX Runtime and the embedded runtimes
that read ONNX."""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path

import torch

from pimpcs.deploy.weights import _weights
from pimpcs.learn.model import MLP


def export_onnx(model: MLP, path: str | os.PathLike[str], opset: int = 17) -> Path:
    """Save ``model`` as float32 ONNX: input ``s`` (batch, n_in) -> output ``u_c`` (batch, n_out).

    Uses the TorchScript-based exporter (``dynamo=False``): the dynamo exporter of torch 2.13
    needs ``onnxscript``, which the legacy one does not, and this graph (Gemm and elementwise ops)
    is exactly what the legacy exporter handles well. Opset 17 keeps older runtimes able to read
    it. The file is validated with ``onnx.checker`` before returning.
    """
    # onnx is imported where used: importing this module does not load it (docs/development.md,
    # Imports)
    import onnx

    path = Path(path)
    m = copy.deepcopy(model).float().eval().cpu()
    n_in = _weights(model).n_in
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(
            m,
            (torch.zeros(1, n_in),),
            str(path),
            input_names=["s"],
            output_names=["u_c"],
            dynamic_axes={"s": {0: "batch"}, "u_c": {0: "batch"}},
            opset_version=opset,
            dynamo=False,
        )
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    return path


__all__ = ["export_onnx"]
