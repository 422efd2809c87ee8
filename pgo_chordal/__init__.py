"""pgo_chordal: 3D pose-graph optimisation on the chordal error function.

Sub-packages (README "Layout"): ``core`` (the maths, numpy/scipy only), ``io`` (files), ``backend``
(the node's logic without ROS), ``node`` (rclpy wiring), ``cli``, ``sim``, ``experiments``, ``bench``.
Only ``node``, ``cli`` and :mod:`msg_adapters` import ROS (test/test_architecture.py). Conventions:
docs/design.md.
"""

__version__ = "0.1.0"
