"""Training (torch): networks, replay, IQN/DQN trainer, curriculum, evaluation in training.

This is one of the two subpackages allowed to import torch (the other is `asvnav.export`).
Nothing under `asvnav.policies` or `asvnav.runtime` may import it.
"""
