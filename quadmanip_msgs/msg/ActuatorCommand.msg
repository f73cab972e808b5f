# Actuator command u (eq:dyn_gen, eq:ufinal), answering the Measurement with the same stamp and tick.
std_msgs/Header header
uint64 tick
# u = [F1, F2, F3, F4, tau_m1, tau_m2]: rotor thrusts [N], servo torques of joints 1, 2 [N m]
float64[6] u
# bit flags: 1 = holding last safe command (bad input), 2 = failsafe position hold,
#            4 = damped Jacobian inverse active, 8 = estimate stale (zero contact wrench used)
uint32 status
