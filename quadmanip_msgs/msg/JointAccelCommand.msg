# Desired joint-space acceleration of the controlled coordinates (eq:qdd_des) from the impedance controller.
std_msgs/Header header
uint64 tick
# zeta = [x, y, z, psi, theta1, theta2]: ddzeta_des in m/s^2 and rad/s^2
float64[6] ddzeta_des
# task-space desired acceleration ddchi_e^des (eq:xe_des), same layout as TaskReference.ddchi
float64[6] ddchi_des
# smallest singular value of J_zeta used for the inverse (damped below a threshold)
float64 jacobian_sigma_min
uint32 status
