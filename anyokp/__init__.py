"""AnyOKP: one-shot, instance-aware object keypoints from one support image (Qin et al.).

The heavy parts (torch models) load on first use, so `import anyokp.metrics` stays light.
"""
import os as _os
import sys as _sys

if "torch" not in _sys.modules:
    # torch's OpenMP workers otherwise spin for ~10 ms after each parallel region (libgomp's default), taking a
    # core from the compiled BPP passes that follow its matmul (and from other processes): on the loaded 2-core
    # machine the BPP's CPU time fell from ~89 to ~57 ms with sleeping workers. Set before torch loads libgomp.
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .errors import AnyOKPError  # noqa: E402
from .types import Detection, Instance  # noqa: E402

__all__ = ["AnyOKP", "AnyOKPError", "Detection", "Instance", "Prototypes"]


def __getattr__(name: str):
    if name == "AnyOKP":
        from .pipeline import AnyOKP

        return AnyOKP
    if name == "Prototypes":
        from .prototypes import Prototypes

        return Prototypes
    raise AttributeError(f"module 'anyokp' has no attribute {name!r}")
