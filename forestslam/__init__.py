"""Forest SLAM application: config, calibration, sequences, synthetic forest, pipeline, evaluation, CLI."""

__version__ = "0.1.0"
