# The paper's experiment ("Simulation Results"): end-effector helix + quintic orientation, contact
# model eq:Tl with S_c = 0.1 I6 and D_c = 0.01 I6, wind (eq:Fwxy), sensor noise N(1e-3, 5e-3), the
# 10 % uncertainty step on M(q) and N at 15 s, 30 s long. Every number of the paper's tables comes
# from the parameter file (quadmanip_model/config/paper.params.yaml); keys: docs/scenarios.md.
name: paper
description: "Khalifa, Fanni & Khalifa, Simulation Results: helix + quintic orientation, contact, wind, noise, 10 % step at 15 s"
duration: 30.0            # [s]
seed: 1                   # measurement-noise generator seed
params: {}                # overrides of the parameter file (dotted or nested keys); none: the paper's
plant:
  start_position: [0.0, 0.0, 1.0]   # [m] hover here, level, arm hanging (theta1 = theta2 = 0)
  start_yaw: 0.0                    # [rad]
  noise: true
  substeps: 1                       # RK4 substeps per 1 ms tick (docs/deviations.md, Simulator)
  events:
    # "a step disturbance is applied at 15 s to both the inertia matrix M(q) and the control matrix N
    # (actuators' losses) with 10 % error"
    - {time: 15.0, kind: uncertainty, inertia_scale: 1.1, actuator_scale: 0.9}
reference:                # [chosen] the paper gives no numbers (docs/deviations.md, Control)
  kind: helix_quintic
  start_time: 1.0         # [s] the start pose is held before
  helix:
    radius: 0.15          # [m]
    pitch: 0.10           # [m] climb per turn
    period: 10.0          # [s] per turn at cruise speed
    turns: 2.0
    ramp_time: 3.0        # [s] quintic speed ramps
  orientation:
    # [t (s), d_psi, d_theta, d_phi (rad, offsets from the start orientation)]; rest-to-rest quintics
    waypoints:
      - [2.0, 0.0, 0.0, 0.0]
      - [6.0, 0.3, 0.15, -0.15]
      - [10.0, 0.3, -0.15, 0.15]
      - [14.0, 0.0, 0.0, 0.2]
      - [18.0, -0.3, 0.15, 0.0]
      - [22.0, 0.0, 0.0, 0.0]
