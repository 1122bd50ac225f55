"""Synthetic forest sequences, our test data and the embedded demo.

`ForestWorld` (world.py) is the deterministic scene + trajectory + stereo rig with a ray-cast
renderer (`render`, `depth`); `synthesize` (writer.py) writes a BotanicGarden-layout bag with
ground truth, calibration, a ground-truth scan and metadata. Geometry is in scene.py, the
trajectories in path.py, the world-fixed textures in textures.py.
"""

from forestslam.datasets.synth.world import ForestWorld
from forestslam.datasets.synth.writer import CONDITION_NAMES, condition_kwargs, synthesize

__all__ = ["CONDITION_NAMES", "ForestWorld", "condition_kwargs", "synthesize"]
