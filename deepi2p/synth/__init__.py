"""The synthetic world: procedural street scenes seen by a KITTI-like camera and
lidar, written in the KITTI Odometry layout (``deepi2p synth``).

``generate`` writes a dataset; ``build_world`` + ``render_frame`` give one
frame in memory with the object-id buffers of its pixels and points.
"""

from .render import Frame, SequenceWorld, SynthConfig, build_world, render_frame
from .scene import Density
from .writer import generate

__all__ = ["Density", "Frame", "SequenceWorld", "SynthConfig", "build_world", "generate", "render_frame"]
