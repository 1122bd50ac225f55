"""Back end: the GTSAM keyframe factor graph (local BA over stereo landmarks, loop factors, global optimisation)."""

from __future__ import annotations

__all__ = ["Backend", "LocalBAStats"]


def __getattr__(name: str):
    # lazy, so that `backend.config` (read by every config load) does not import gtsam
    if name == "Backend":
        from backend.backend import Backend

        return Backend
    if name == "LocalBAStats":
        from backend.local_ba import LocalBAStats

        return LocalBAStats
    raise AttributeError(f"module 'backend' has no attribute {name!r}")
