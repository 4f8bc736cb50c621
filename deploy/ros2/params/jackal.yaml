# sacp_agent on a Clearpath Jackal (J100) running Clearpath's ROS 2 stack: its topics and
# TF live under the robot's namespace (/j100_0000; run with -r __ns:=/j100_0000, as the
# launch file does). Check yours with `ros2 topic list` and `ros2 topic info -v`.
/**:
  ros__parameters:
    scan_topic: sensors/lidar2d_0/scan
    odom_topic: platform/odom/filtered
    cmd_vel_topic: cmd_vel             # the base takes TwistStamped (cmd_vel_stamped: true)
    cmd_vel_stamped: true
    goal_topic: /goal_pose             # absolute: RViz publishes outside the namespace
    tf_topic: tf                       # Clearpath publishes TF in the namespace
    tf_static_topic: tf_static
    base_frame: base_link
    global_frame: ""                   # "map" with a localiser (AMCL, slam_toolbox) on TF
    laser_from_tf: true                # the mount from base_link -> lidar2d_0_laser
    laser_x: 0.0                       # used only while TF has no such transform
    laser_y: 0.0
    laser_yaw: 0.0
    scan_rate_hz: 5.0                  # the rate the edge's planners run at
    autostart: true                    # false under nav2_lifecycle_manager
    rviz: false                        # true: ~/plan, ~/waypoint, ~/local_costmap for RViz
    # The agent: a Jackal's footprint and limits (the defaults), watchdog and shield.
    robot:
      footprint:
        length: 0.42
        width: 0.33
      limits:
        v_max: 0.5
        v_min: -0.3
        w_max: 1.2
        acc_v: 1.0
        acc_w: 3.0
        dec_v: 1.5
    command_timeout: 0.24
    max_command_age: 0.15
    shield:
      enabled: true
      horizon_s: 1.0
      slow_margin: 0.05
      stop_margin: 0.02
