# The message of /tf and /tf_static: the transforms of one broadcast.
geometry_msgs/TransformStamped[] transforms
