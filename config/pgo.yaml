# Parameters of the pgo_chordal node (pgo_node), every one of them, with its default value.
# Each is defined once, as a field of BackendConfig (pgo_chordal/backend/config.py) or NodeSettings
# (pgo_chordal/node/params.py), with the same name, unit and default as here; test_node_params checks
# every key and value of this file against those fields, and that every field is here.
# Use: ros2 run pgo_chordal pgo_node --ros-args --params-file config/pgo.yaml
# Units: metres, radians, seconds. Write floats with a decimal point.
# Tuned for the sample bags in bags/ (20 Hz odometry, loop closures on odometry-sample stamps).
pgo_chordal:
  ros__parameters:
    # rclpy's own: take the ROS clock from /clock (bag replay). The node stamps everything with message
    # stamps, so this only changes the MCAP log times. `pgo-chordal replay` sets it to true.
    use_sim_time: false

    # --- frames ---------------------------------------------------------------------------
    # Frame of the corrected path, pose and markers (parent of the map -> odom TF).
    map_frame: map
    # Frame of the odometry poses (child of the map -> odom TF).
    odom_frame: odom
    # Robot body frame: the <base_frame> a loop-closure frame_id "<base_frame>@<sec>.<nanosec>" must name.
    base_frame: base_link
    # Reject loop closures whose frame_id names another base frame (counted as bad_frame_id).
    check_loop_closure_base_frame: true

    # --- keyframes: a new one when ANY threshold is reached since the latest keyframe -------
    # Travelled odometry path length [m]; 0 disables.
    keyframe_distance_m: 0.3
    # Odometry rotation angle [rad] (about 15 degrees); 0 disables.
    keyframe_angle_rad: 0.26
    # Elapsed time [s] (keeps a stationary robot's graph alive); 0 disables.
    keyframe_interval_s: 5.0
    # A keyframe stays pending this long [s] before it joins the graph; loop-closure stamps in this
    # window can still insert keyframes exactly. Keep it above the loop-closure front-end's latency.
    seal_delay_s: 1.0

    # --- loop-closure stamp matching -----------------------------------------------------------
    # A loop-closure stamp takes the nearest keyframe at most this far away [s]; else a stamp in the
    # pending window (after the last sealed keyframe) inserts a keyframe there; the odometry at a stamp
    # needs a sample this close. 0.05 s = one odometry period of the sample bags.
    stamp_tolerance_s: 0.05
    # Older stamps (no insertion possible) match the nearest keyframe at most this far away [s]. The
    # offset between a stamp and its keyframe is always compensated with the odometry between them
    # (and the loop closure's covariance grows by the odometry's over the offset). >= stamp_tolerance_s.
    loop_closure_match_window_s: 1.0
    # Keyframe insertion uses odometry at most this old, back from the newest sample [s] (>= seal_delay_s).
    odometry_buffer_duration_s: 10.0
    # Keyframe insertion uses at most this many of the newest odometry samples.
    odometry_buffer_max_samples: 2000
    # Odometry samples kept for the offset compensation (112 bytes each, 400 with
    # odometry_covariance_source 'message'); 360000 = 5 h at 20 Hz, 40 MB. Oldest dropped first.
    odometry_history_max_samples: 360000

    # --- odometry edge covariance -----------------------------------------------------------
    # 'config': the noise model below; 'message': from the Odometry messages' cumulative covariances
    # (the difference of two keyframes' covariances, rotated into the earlier frame, floored below).
    odometry_covariance_source: config
    # 'fixed': sigmas per edge; 'distance': sigmas per sqrt(metre) of travelled path (random walk).
    odometry_noise_model: distance
    # Sigma of x, y, z in the base frame [m] (per edge, or per sqrt(m) with 'distance').
    odometry_sigma_translation_m: [0.05, 0.05, 0.02]
    # Sigma of roll, pitch, yaw [rad] (per edge, or per sqrt(m) with 'distance').
    odometry_sigma_rotation_rad: [0.01, 0.01, 0.03]
    # 'distance' model: an edge counts as at least this long [m] (turning on the spot).
    odometry_distance_floor_m: 0.1
    # 'message' source: lower bound (Loewner order) of an edge's translation sigma [m].
    odometry_message_floor_sigma_translation_m: 0.001
    # 'message' source: lower bound (Loewner order) of an edge's rotation sigma [rad].
    odometry_message_floor_sigma_rotation_rad: 0.001

    # --- odometry discontinuities: a spike is rejected, a jump / restart / frame change starts a segment --
    # An odometry step faster than this [m/s] (beyond odometry_jump_tolerance_m) is a discontinuity: rejected
    # as a spike (odometry_spike) when the next message continues the one before, else a new odometry
    # segment starts there (bridged to the previous one until loop closures reconnect them); 0 disables.
    odometry_max_speed_m_s: 50.0
    # The same for the step's rotation [rad/s] (beyond odometry_jump_tolerance_rad); 0 disables.
    odometry_max_angular_speed_rad_s: 20.0
    # Translation [m] a step may always make, whatever its duration (stamp jitter).
    odometry_jump_tolerance_m: 0.5
    # Rotation [rad] a step may always make, whatever its duration.
    odometry_jump_tolerance_rad: 0.5
    # A position within this [m] of the odometry origin after one that was not: a front-end restart
    # (a discontinuity, as above); 0 disables.
    odometry_reset_tolerance_m: 1.0e-6
    # 'message' source: a cumulative covariance whose trace falls below this fraction of the previous
    # message's is a front-end restart (a discontinuity, as above); 0 disables.
    odometry_covariance_reset_ratio: 0.1
    # The bridge edge between two odometry segments: no motion, this sigma on x, y, z [m]; released (weight
    # 0) once loop closures reconnect the segments. Also the largest sigma of a 'message' odometry edge.
    odometry_bridge_sigma_translation_m: 10.0
    # ... and on roll, pitch, yaw [rad].
    odometry_bridge_sigma_rotation_rad: 1.0

    # --- loop closures ----------------------------------------------------------------------
    # Default covariance of a loop closure sent with an all-zero covariance (used and counted):
    # sigma of x, y, z [m] ...
    loop_closure_sigma_translation_m: [0.1, 0.1, 0.1]
    # ... and of roll, pitch, yaw [rad].
    loop_closure_sigma_rotation_rad: [0.05, 0.05, 0.05]
    # Accepted loop closures that make an optimisation due (more arriving during a run are coalesced).
    loop_closures_per_optimization: 1
    # Loop closures with a stamp ahead of the newest odometry (ROS 2 gives no order between two topics)
    # are held, at most this many (about 1 kB each), and placed when the odometry reaches their stamps;
    # when full, the one furthest ahead is rejected (hold_overflow). 0: not held (rejected as
    # unmatched_stamp_i / _j).
    loop_closure_hold_max_count: 20000
    # A loop closure is held for at most this much odometry [s, odometry stamps]: one further ahead of the
    # newest odometry is rejected (hold_expired) when it arrives (held before any odometry: when that arrives).
    loop_closure_hold_max_s: 300.0
    # Reject a message whose quaternion norm differs from 1 by more than this.
    quaternion_tolerance: 0.001

    # --- solver -----------------------------------------------------------------------------
    # Error function: chordal | standard | chordal-then-standard.
    error_function: chordal
    # gn (Gauss-Newton) | lm (Levenberg-Marquardt).
    solver: gn
    # Maximum iterations of one optimisation (warm-started from the current estimate).
    max_iterations: 20
    # Absolute singular-value floor of the 12-D information projection (the paper's, V-E); 0: the relative
    # floor, relative_epsilon times each edge's own weakest measured singular value (docs/optima.md, "Epsilon").
    epsilon: 0.0
    # The relative floor's factor (while epsilon is 0); the library's and pgo-chordal optimize's default too.
    relative_epsilon: 1.0
    # Optimise after a loop closure only the region its new edges moved (docs/design.md §5.11): grown while a
    # vertex next to it would lower the chi2 by more than incremental_tolerance x chi2; false: the whole graph.
    # ~/optimize (and the end of a replay) is always a whole-graph run.
    incremental: true
    # A vertex next to the optimised region joins it while moving it alone would lower the chi2 by more than
    # this times the whole graph's chi2.
    incremental_tolerance: 1.0e-07
    # With idle_refinement: the tolerance of the first loop closure's run after a refinement (or any whole-graph
    # run), ten times tighter for each run after it down to incremental_tolerance: what such a run leaves is what
    # the refinement's step removes (docs/design.md §5.11). 0: incremental_tolerance for every run.
    incremental_loose_tolerance: 1.0e-05
    # After a local run, once nothing else is due, one whole-graph Gauss-Newton step: local runs leave the estimate
    # ~5e-4 of the chi2 above the batch optimum, a smooth deformation of the whole map that one step removes
    # (docs/design.md §5.11). A loop closure arriving during it interrupts it; it runs again after the closure's run.
    idle_refinement: true
    # The refinement's step in a child process at the lowest CPU priority, one MKL thread: a loop closure's run
    # starts at once instead of waiting for the step's factorisation to end. false: in this process (interrupted
    # between the step's phases).
    refinement_process: true

    # --- wrong loop closures ----------------------------------------------------------------
    # Robust kernel on the loop closures: dcs (dynamic covariance scaling) | huber | cauchy | none.
    robust_kernel: dcs
    # Kernel width (huber/cauchy: a residual norm; dcs: phi, a chi2 value); 0.0 = the kernel's default
    # (the 95% chi2 quantile with 6 dof, 12.59, or its square root).
    robust_delta: 0.0
    # Consistency gate: after the robust optimisation, reject a new loop closure whose standard
    # residual exceeds gate_max_ratio times the gate_quantile chi2 (6 dof) quantile (weight 0, counted
    # as "inconsistent", drawn in the markers' rejected_edges), then re-optimise without it.
    consistency_gate: true
    # Chi2 (6 dof) quantile the residual is normalised by (0.99: 16.81).
    gate_quantile: 0.99
    # A new loop closure is rejected when its normalised residual exceeds this.
    gate_max_ratio: 1.0

    # --- outputs ----------------------------------------------------------------------------
    # Publish map -> odom on /tf (tf2_msgs/TFMessage; make setup builds it into the venv; ~/map_to_odom always).
    publish_tf: true
    # Period [s] of map -> odom on /tf, and after every optimisation (0: with every corrected pose).
    transform_publish_period_s: 0.05
    # /tf is stamped with the newest odometry stamp plus this [s], as slam_toolbox's transform_timeout.
    transform_timeout_s: 0.1
    # Publish ~/graph_markers (MarkerArray: keyframes, odometry and loop-closure edges).
    publish_markers: true
    # Minimum wall time [s] between ~/path (and ~/graph_markers) publications caused by new keyframes
    # (0: after every new keyframe; a 2000-pose Path costs ~60 ms of Python to build and send).
    # A publication after an optimisation is never delayed.
    path_publish_period_s: 0.5
    # Period [s, steady clock] of /diagnostics (also sent after every optimisation).
    diagnostics_period_s: 1.0
    # Period [s, steady clock] of ~/input_count (messages taken so far; replay paces itself by it).
    input_count_period_s: 0.02
    # Per-reason rate limit [s] of the warnings about rejected messages.
    warning_throttle_s: 5.0

    # --- logging ----------------------------------------------------------------------------
    # none | mcap | rerun | both
    log_backend: none
    # rosbag2 MCAP log (a .mcap file, or a bag directory): inputs as received, every output and
    # per-optimisation statistics (/pgo_chordal/optimization).
    mcap_path: pgo_chordal_log.mcap
    # Rerun recording: a .rrd file path, or a live viewer URL such as rerun+http://127.0.0.1:9876/proxy.
    rerun_target: pgo_chordal_log.rrd
    # Minimum wall time [s] between Rerun keyframe updates outside optimisations (small .rrd files).
    rerun_keyframes_period_s: 1.0
    # MCAP crash safety: at least every this long [s, steady clock] the pending messages are written and
    # the file is made a complete MCAP (summary and footer rewritten after the data). After a SIGKILL the
    # file opens with any MCAP reader and holds everything logged more than this long before. 0: only
    # at shutdown (a killed node then leaves at most what filled whole 8 MiB chunks, recover=True only).
    mcap_flush_interval_s: 1.0
    # Directory ~/save_graph writes graph.g2o and trajectory.tum (TUM: stamp x y z qx qy qz qw) into.
    output_directory: pgo_chordal_output
    # JSON summary written at shutdown (statistics, latencies, trajectory); "" = off.
    summary_path: ""

    # --- crash safety: checkpoints and resume -------------------------------------------------
    # Checkpoint file (.npz, one file written atomically: temporary file + fsync + rename): the whole
    # back-end state (graph, keyframes, estimate, counters, odometry history, pending keyframes and
    # loop closures); "" = no checkpoints. About 112 bytes per odometry sample held (8 MB per hour at 20 Hz).
    checkpoint_path: ""
    # Write the checkpoint each time this many more keyframes are in the graph, and always at shutdown;
    # 0 = only at shutdown.
    checkpoint_every_keyframes: 100
    # Start from this checkpoint instead of an empty graph ("" = fresh start); then feed the odometry
    # after the checkpoint's newest one (`pgo-chordal replay --resume-from FILE` does).
    resume_from: ""
