# Outputs of the two DObs (eq:tau, eq:sys_dis) for one tick, in q order [x,y,z,psi,theta,phi,theta1,theta2].
std_msgs/Header header
uint64 tick
# generalized force the DOb commands (eq:tau) [N, N, N, N m, N m, N m, N m, N m]
float64[8] tau
# estimated disturbance tau_dis_hat (eq:sys_dis), same units
float64[8] tau_dis_hat
# desired acceleration fed to the DObs (zeta part from eq:qdd_des, sigma part from eq:K_sig)
float64[8] ddq_des
# attitude reference sigma_b,r = [theta_r, phi_r] (eq:sigmad) [rad]
float64[2] sigma_ref
uint32 status
