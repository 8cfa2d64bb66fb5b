"""AnyOKP: one-shot, instance-aware object keypoints from one support image (Qin et al.).

The heavy parts (torch models) load on first use, so `import anyokp.metrics` stays light.
"""
from .errors import AnyOKPError
from .types import Detection, Instance

__all__ = ["AnyOKP", "AnyOKPError", "Detection", "Instance", "Prototypes"]


def __getattr__(name: str):
    if name == "AnyOKP":
        from .pipeline import AnyOKP

        return AnyOKP
    if name == "Prototypes":
        from .prototypes import Prototypes

        return Prototypes
    raise AttributeError(f"module 'anyokp' has no attribute {name!r}")
