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
