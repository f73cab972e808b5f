# FTRLS estimate of the environment and wind (eq:SPRLS_hd .. eq:SPRLS_thl).
std_msgs/Header header
uint64 tick
# estimated contact generalized force F_e_hat = Y_e h_l_hat (eq:SPRLS_thl), layout of GroundTruth.contact_wrench
float64[6] contact_wrench
# environment stiffness S_c diagonal [N/m x3, N m/rad x3] and damping D_c diagonal [N s/m x3, N m s/rad x3]
float64[6] stiffness
float64[6] damping
# wind parameters [f_wx1, f_wx2, f_wy1, f_wy2] of eq:Fwxy [N/m^2]
float64[4] wind
# adaptive forgetting factor eta_h (eq:SPRLS_Rg) [1/s] and norm of the residual tau_tilde (eq:SPRLS_ey)
float64 forgetting_factor
float64 residual_norm
# updates skipped for bad input since start
uint32 skipped_updates
uint32 status
