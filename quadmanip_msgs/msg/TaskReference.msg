# End-effector task-space reference (eq:xe_des): chi_e,r and its first two time derivatives.
# chi = [x_e, y_e, z_e (m), psi_e, theta_e, phi_e (rad, ZYX)]; dchi in m/s, rad/s; ddchi in m/s^2, rad/s^2.
std_msgs/Header header
uint64 tick
float64[6] chi
float64[6] dchi
float64[6] ddchi
