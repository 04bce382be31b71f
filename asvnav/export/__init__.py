"""Export (torch): torch -> ONNX, model metadata, import of reference checkpoints."""
