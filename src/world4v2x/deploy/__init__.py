"""Deployment: the trained model as two ONNX graphs (agent side, ego side) and an ONNX Runtime
backend with the PyTorch model's streaming interface; int8 of the encoder. Optional: needs the
``onnx`` extra (``pip install 'world4v2x[onnx]'``); training never imports it."""

from .graphs import AgentGraph, EgoGraph, ExportError, check_exportable

__all__ = ["AgentGraph", "EgoGraph", "ExportError", "check_exportable"]
