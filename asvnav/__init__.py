"""asvnav: decentralized multi-vessel navigation with risk-aware distributional RL.

Importing this package is cheap: it never imports torch, matplotlib or zenoh.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
