# quadmanip: the one parameter file (ROS 2 `ros__parameters` form). Every node loads it with
# `--ros-args --params-file`, and the in-process engine loads the same file.
#
# Values marked [Table SP] are the paper's Table "System Parameters", [Table CP] its Table
# "Controller parameters", [text] the paper's text. Values marked [chosen] are left open by the
# paper; each is explained, with evidence, in docs/deviations.md. SI units throughout (REP-103).
/**:
  ros__parameters:
    robot:
      gravity: 9.81                 # [m/s^2] [chosen] standard gravity, world -z
      base:
        mass: 1.0                   # m [kg] [Table SP]
        inertia: [13.2e-3, 12.5e-3, 23.5e-3]   # Ix, Iy, Iz [kg m^2] about the base CoM, body axes [Table SP]
      rotors:
        arm_length: 0.223           # d [m] [Table SP]
        inertia: 33.2e-6            # Ir [kg m^2] rotor inertia about its spin axis [Table SP]
        k_thrust: [1.6e-5, 1.2e-5, 1.7e-5, 1.5e-5]   # KF1..KF4 [N s^2/rad^2] [Table SP]
        k_drag: [3.9e-7, 2.8e-7, 4.4e-7, 3.1e-7]     # KM1..KM4 [N m s^2/rad^2] [Table SP]
        # rotor j position in the body frame: [chosen] the "+" layout implied by eq:N rows 5-6:
        # rotor 1 at +x, 2 at -y, 3 at -x, 4 at +y (all at distance d, in the plane z_b = 0)
        position_x: [0.223, 0.0, -0.223, 0.0]       # [m]
        position_y: [0.0, -0.223, 0.0, 0.223]       # [m]
        # spin direction about +z_b (+1 counter-clockwise seen from above) [chosen] from the signs of
        # eq:N row 4 (gamma_1, -gamma_2, gamma_3, -gamma_4): the drag reaction is -spin * KM * Omega^2
        spin: [-1.0, 1.0, -1.0, 1.0]
        thrust_max: 6.0             # [N] per rotor [text]
        thrust_min: 0.0             # [N] rotors cannot push [chosen]
      arm:
        # lengths [Table SP]: L0 from the base CoM down to joint 1, L1 joint 1 -> joint 2,
        # L2 joint 2 -> end-effector frame. Arm hangs along -z_b at theta1 = theta2 = 0 [chosen].
        link_lengths: [30.0e-3, 70.0e-3, 85.0e-3]   # L0, L1, L2 [m]
        link_masses: [30.0e-3, 55.0e-3, 112.0e-3]   # m0 (fixed mount), m1, m2 (incl. gripper) [kg] [Table SP]
        # link inertia: [chosen] each link a thin uniform rod along its length with CoM at mid-length;
        # the radius sets the small inertia about the rod axis
        link_radius: 0.01           # [m] [chosen]
        torque_max: [0.7, 0.4]      # servo torque limits of joints 1, 2 [N m] [text]
    environment:
      # contact model eq:Tl: F_e = S_c chi_e + D_c dchi_e  [Table CP]
      kind: "linear"                # "linear" (eq:Tl, everywhere) | "surface" (unilateral) | "none"
      stiffness: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]     # S_c diagonal [N/m x3, N m/rad x3]
      damping: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01] # D_c diagonal [N s/m x3, N m s/rad x3]
    wind:
      enabled: true
      effective_area_1: 0.16        # A_e1 [m^2] [Table CP]
      effective_area_2: 0.032       # A_e2 [m^2] [Table CP]
      reference_altitude: 1.0       # z0 [m] [Table CP]
      reference_speed: 3.0          # V_wz0 [m/s] [Table CP]
      direction: 0.7853981633974483 # psi_w [rad] [chosen] 45 deg: both world axes see wind
    sensors:
      noise_mean: 1.0e-3            # [m or rad] [text]
      noise_std: 5.0e-3             # [m or rad] [text]
      rate: 1000.0                  # [Hz] [text]
    control:
      rate: 1000.0                  # [Hz] [text]
      dob:
        # zeta = [x, y, z, psi, theta1, theta2]; sigma = [theta, phi]
        # M_n [chosen] (Table CP: zeta {0.02, 0.02, 2, 0.05, 0.01, 0.01}, sigma {0.05, 0.05}): with the
        # paper's sensor noise the Table values saturate the actuators (and theta2 is unstable), see
        # deviations "Control"; here alpha = M_n/M_ii = 0.3, 0.3, 0.1, 0.05, 1, 1 and 0.5, 0.5
        zeta_nominal_inertia: [0.36, 0.36, 0.12, 0.0012, 0.0016, 0.00027]   # M_n_zeta [chosen]
        sigma_nominal_inertia: [0.0075, 0.008]                              # M_n_sigma [chosen]
        velocity_filter_bandwidth: 100.0                            # g_v [rad/s] [Table CP], all axes
        zeta_bandwidth: [2.0, 2.0, 5.0, 10.0, 20.0, 20.0]           # g_i [rad/s] [chosen] see deviations
        sigma_bandwidth: [5.0, 5.0]                                 # g_sigma [rad/s] [chosen]
      attitude:
        # Table CP "K_p / K_d = 20 I2" read as the ratio K_p / K_d = 20 1/s [chosen reading, deviations];
        # K_d = 40 1/s [chosen] -> K_p = 800 1/s^2 (omega_n 28.3 rad/s, zeta 0.707)
        kp: [800.0, 800.0]          # K_p_sigma [1/s^2]
        kd: [40.0, 40.0]            # K_d_sigma [1/s]
        # not yet in the schema, defaults in quadmanip_control/controller.py [chosen]:
        #   reference_bandwidth: 40.0   2nd-order prefilter on sigma_b,r [rad/s]
        #   max_tilt: 0.6               limit on sigma_b,r [rad]
      impedance:
        stiffness: [20.0, 20.0, 30.0, 50.0, 100.0, 500.0]           # S_c,d [Table CP]
        damping: [15.0, 15.0, 25.0, 100.0, 100.0, 100.0]            # D_c,d [Table CP]
        jacobian_damping_threshold: 1.0e-3   # [chosen] sigma_min of J_zeta below which a damped inverse is used
        # not yet in the schema, defaults in quadmanip_control/controller.py [chosen]:
        #   sigma_mode: smoothed            sigma in eq:xedot/eq:qdd_des through a 2nd-order low-pass
        #   sigma_bandwidth: 2.0            [rad/s] of that low-pass
        #   inversion: decoupled            eq:qdd_des without the joint -> EE-position block
        #   quadratic_velocity_bandwidth: 10.0   [rad/s] rate filter of the dJ dq terms
    estimation:
      min_forgetting_factor: 0.8    # eta_h^min [Table CP]
      forgetting_gain: 5.0          # gamma_g [Table CP]
      # The estimator's own settings, all [chosen] (evidence: docs/deviations.md "Estimation").
      forgetting_mode: "rate"       # "rate": eq:SPRLS_R literal, eta in 1/s | "factor": eta per forgetting_period
      forgetting_period: 1.0e-3     # [s] T_eta of mode "factor" (1 ms: the classic per-sample factor)
      information_floor: 1.0e-6     # eps: forgetting pulls R^-1 towards eps I (no wind-up, R <= 1/eps)
      initial_information: 1.0e-2   # R^-1(t0) = this * I (weight of the prior h0)
      inertial_parameters: "none"   # rigid-body block h_i: "none" (known, nominal) | "gravity" | "all"
      estimate_wind: true           # estimate h_w (else held at zero)
      target: "applied"             # regression target: "applied" tau = B u | "dob" tau_dis_hat + M_n ddq
      regression_filter: "svf"      # "svf": W = g^3/(s+g)^3 on both sides | "naive": raw q, 1st-order g_v
      svf_bandwidth: 5.0            # [rad/s] g of W, applied to q, tau and chi_e (regression)
      svf_order: 3.0                # order of W (integer, 3..6)
      output_bandwidth: 10.0        # [rad/s] lag-compensated SVF on chi_e for F_e_hat = Y_e h_l
      naive_velocity_bandwidth: 100.0  # [rad/s] g_v of the "naive" baseline [Table CP]
      warmup_time: 2.0              # [s] no FTRLS update during the SVF start transient
      input_effectiveness: true     # estimate c in tau_applied = (1 - c) B u (one more column) [chosen]
      # forgetting-rate multipliers per parameter block [contact S_c D_c, wind, input effectiveness c]
      # [chosen]: [1, 1, 1] = the paper's single rate. [0.1, 1, 5] removes the 15 s transient on the
      # engine but folds the z contact force into c (deviations "End to end"): opt-in, not the default
      block_forgetting_scale: [1.0, 1.0, 1.0]
