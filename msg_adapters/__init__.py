"""msg_adapters: the only code that knows ROS 2 message layouts.

Pure functions between ROS messages (``nav_msgs``, ``geometry_msgs``,
``visualization_msgs``, ``diagnostic_msgs``) and the library's plain types
(poses ``(R, t)`` as numpy arrays, 6x6 covariances in the *standard*
parametrisation, integer nanosecond stamps):

* :mod:`.stamps`      ``builtin_interfaces/Time`` <-> integer nanoseconds
* :mod:`.covariance`  ROS ``(x, y, z, rot_x, rot_y, rot_z)`` <-> standard ``(x, y, z, q_x, q_y, q_z)``
* :mod:`.validation`  reasons an incoming message is rejected (never raises)
* :mod:`.odometry`    ``nav_msgs/Odometry`` <-> :class:`~.odometry.OdometrySample`
* :mod:`.loop_closure` ``geometry_msgs/PoseWithCovarianceStamped`` <-> :class:`~.loop_closure.LoopClosure`
* :mod:`.outputs`     Path, pose, TF, graph markers, diagnostics
* :mod:`.bag`         rosbag2-compatible MCAP bag writing and reading

Submodules are imported on use: importing this package loads no message classes.
"""
