"""The simulator core: batched numpy, float64, no I/O, no torch, no zenoh."""
