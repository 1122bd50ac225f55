"""User-facing errors: the CLI prints their message (which names the file, topic or key) and exits 2."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: a file, topic, key or value that cannot be used, with what to do."""


def user_error_types() -> tuple[type[BaseException], ...]:
    """Error types of the library that the CLI reports as user errors (no traceback)."""
    from forestslam.datasets.calibration import CalibrationError
    from forestslam.config import ConfigError
    from forestslam.datasets.trajectory import TrajectoryError
    from frontend.features.base import FeatureFrontendError
    from frontend.weights import WeightsError
    from mapping.fusion import MapFileError

    return (UserError, ConfigError, CalibrationError, TrajectoryError, WeightsError, FeatureFrontendError,
            MapFileError)


def caused_by_interrupt(exc: BaseException) -> bool:
    """True when a KeyboardInterrupt is in the chain of causes of `exc`: a C extension interrupted
    while it loads (pybind11's "ImportError: initialization failed") re-raises Ctrl-C that way."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False
