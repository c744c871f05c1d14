"""The network model: the layer kinds (``layers/``: one module per kind, each owning its
forward, bound lowering, torch, ONNX and simplification hooks, and the registry), the
Network they form (``model.py``) and how networks come in: checkpoint files
(``checkpoint.py``), student architectures (``architecture.py``), torch modules
(``modules.py``, ``tracing.py``), ONNX files (``onnx_reader.py``), the chain both graph
readers fold into (``chain.py``), and ``load.py`` over them all. ``ops.py`` holds the
affine operators the kinds lower to for the bound engine.

This layer sits below the bound engine and imports nothing above ``core``. Its public
names are re-exported here and imported on first use (``sensopt.network.Network``).
"""
from __future__ import annotations

from ..core.lazy import lazy_exports


_EXPORTS = {
    "Network": "model", "network_from_layers": "model", "weights_sha256": "model",
    "NetworkError": "errors",
    "load_network": "load", "load_model": "load", "code_of": "load", "torch_class_of": "load",
    "refuse_code_from_file": "load",
    "load_state_dict_file": "checkpoint",
    "from_module": "modules", "from_traced": "tracing", "read_onnx": "onnx_reader",
    "check_float32": "onnx_reader", "LayerChain": "chain",
    "StudentArch": "architecture", "PRESETS": "architecture", "parse_arch": "architecture",
    "from_state_dict": "architecture",
    "Layer": "layers", "KINDS": "layers", "LAYER_TYPES": "layers", "Conv2d": "layers", "Linear": "layers",
    "ReLU": "layers", "Flatten": "layers", "AvgPool2d": "layers", "MaxPool2d": "layers",
    "BatchNorm": "layers",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


