# Actuator command u (eq:dyn_gen, eq:ufinal), answering the Measurement with the same stamp and tick.
std_msgs/Header header
uint64 tick
# u = [F1, F2, F3, F4, tau_m1, tau_m2]: rotor thrusts [N], servo torques of joints 1, 2 [N m]
float64[6] u
# bit flags (docs/interfaces.md "Status bits"; quadmanip_model.supervision.STATUS_*):
#   1 = holding the last safe output (bad input or stale measurement), 2 = failsafe position hold
#   (acceleration command stale), 4 = damped Jacobian inverse active, 8 = estimate stale (zero
#   contact wrench used), 16 = measurement stale, 32 = reference stale (last good pose held)
uint32 status
