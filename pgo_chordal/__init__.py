"""pgo_chordal: 3D pose-graph optimisation on the chordal error function.

The library (everything but :mod:`pgo_chordal.node.pgo_node`) needs only numpy and scipy and
never imports ROS. See ``DESIGN`` conventions in :mod:`pgo_chordal.core.se3`.
"""

__version__ = "0.1.0"
