"""Per-vessel runtime: one process per vessel, zenoh + onnxruntime. Never imports torch."""
