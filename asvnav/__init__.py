"""asvnav: decentralized multi-vessel navigation with risk-aware distributional RL.

Importing this package is cheap: it never imports torch, matplotlib or zenoh.
"""

__version__ = "0.1.0"
__all__ = ["BLAS_THREADS_DEFAULT", "__version__"]

#: OpenBLAS threads of an asvnav process unless OPENBLAS_NUM_THREADS says otherwise: the
#: `asvnav` command sets it before numpy is imported (asvnav.cli), and a Ray connection
#: gives it to every worker (asvnav.cluster.connect). docs/safety.md has the measurements.
BLAS_THREADS_DEFAULT = "1"
