"""quadmanip_model: The quadrotor-manipulator as math: parameters, kinematics, Jacobians, Pinocchio dynamics, input map, wind and contact models, FTRLS regressor. No rclpy."""
