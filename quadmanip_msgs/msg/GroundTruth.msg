# Ground truth from the simulator at the same instant as the Measurement of the same tick.
# Not available on a real aircraft; used for evaluation only. Frame: world (REP-103).
std_msgs/Header header
uint64 tick
# true generalized coordinates, velocities, accelerations (same order and units as Measurement.q;
# dq in m/s and rad/s, ddq in m/s^2 and rad/s^2)
float64[8] q
float64[8] dq
float64[8] ddq
# true end-effector pose chi_e = [p_e (m), Phi_e = (psi_e, theta_e, phi_e) ZYX (rad)] and its rate
float64[6] chi_e
float64[6] dchi_e
# end-effector reference chi_e,r at this tick (same layout as chi_e), NaN when unknown
float64[6] chi_e_ref
# true contact generalized force F_e = S_c chi_e + D_c dchi_e (eq:Tl): [N, N, N, N m, N m, N m]
# in the chi_e coordinates (force on p_e; moments conjugate to the ZYX rates)
float64[6] contact_wrench
# true wind force on the base in world [N] (eq:Fwxy; z component 0)
float64[3] wind_force
# true actuator input after saturation and actuator losses [N x4, N m x2]
float64[6] u_applied
