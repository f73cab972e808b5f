# Measured generalized coordinates of the quadrotor-manipulator (paper eq:dyn_gen, q).
# Only positions are measured (paper "Simulation Environment"); velocities are estimated by consumers.
# header.stamp: sim (or wall) time of the sample; header.frame_id: "world" (REP-103, ENU, z up).
std_msgs/Header header
# q = [x, y, z, psi, theta, phi, theta1, theta2]
#   x, y, z        [m]   base (quadrotor CoM) position in world
#   psi, theta, phi [rad] ZYX yaw-pitch-roll of the base (eq:Rb)
#   theta1, theta2 [rad] arm joint angles
float64[8] q
# tick index k of the 1 kHz loop (t_k = k * dt); lets consumers detect gaps and reordering
uint64 tick
