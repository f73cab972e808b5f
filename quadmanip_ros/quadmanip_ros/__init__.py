"""quadmanip_ros: the ROS 2 adapter toolkit shared by the quadmanip nodes.

Only adapters live here (topic names and QoS, parameter declaration from the one parameter file,
lockstep tick buffers, the executor loop with signal handling, diagnostics). Algorithms live in the
rclpy-free cores of quadmanip_model, quadmanip_sim, quadmanip_control and quadmanip_estimation.
"""
