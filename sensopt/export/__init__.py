"""Certificates out: one certified piece as ONNX (with its float32 error bound) and VNN-LIB."""
