"""Certificates out, and back in: one certified piece, or a whole case with its instances CSV
and a violated case's counterexample, as ONNX and VNN-LIB for other verifiers (``piece.py``,
``case.py``, ``vnnlib.py``; the graph's float error bound in ``floaterror.py``), and a saved
result re-derived from its inputs (``rederive.py``, ``sensopt verify``).

This layer sits above certification and the bound engine, beside sensitivity. Its public
names are re-exported here and imported on first use (``sensopt.export.export_piece``): the
ONNX writer needs the optional onnx package only when it writes.
"""
from __future__ import annotations

from ..core.lazy import lazy_exports


_EXPORTS = {
    "export": "piece", "export_piece": "piece", "bound_piece": "piece", "evaluation_error": "piece",
    "onnx_model": "piece", "clamp_ends": "piece", "load_inputs": "piece", "Piece": "piece",
    "ExportError": "piece", "VnnlibError": "vnnlib",
    "export_case": "case", "counterexample": "case", "WIDENING_SHARE": "piece",
    "verify": "rederive", "Verification": "rederive", "VerifyError": "rederive",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


