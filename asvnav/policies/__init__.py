"""Policies (no torch): the Policy interface, a registry, APF/RVO baselines, ONNX policies."""
