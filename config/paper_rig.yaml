# The paper rig (Song et al., Table 1 and Table 2) with the unit readings and assumed values of
# docs/interpretation.md. This set is the reference: change a copy, not this file.
plant:
  bulk_modulus_Pa: 1.517e9            # beta, Table 2 (printed unit '(s-1)' read as Pa)
  density_kg_m3: 830.4                # rho, Table 2
  supply_pressure_Pa: 5.5e6           # p_s, Table 2 'P_L (MPa) 5.5'
  area_A_m2: 3.25e-4                  # A1, Table 2
  area_B_m2: 2.1e-4                   # A2, Table 2
  flow_gain_m3_per_s_A: 18.2e-3       # Kq, x_v as equivalent valve current (A)
  valve_gain_A_per_V: 1.54e-3         # k_s, Table 2 '1.54 (m/Ma)' read as mA/V
  valve_time_constant_s: 3.5e-3       # tau, Table 2
  flow_pressure_coeff_m3_per_s_Pa: 2.0e-11   # Kc, Table 2
  leakage_m3_per_s_Pa: 2.0e-14        # Cin + Cec, Table 2
  viscous_friction_N_s_per_m: 1.0e4   # F_V, Table 2
  coulomb_friction_N: 4.0             # F_C, Table 2
  coulomb_smoothing_m_per_s: 1.0e-3   # assumed (tanh smoothing of sgn)
  mass_kg: 40.0                       # m, Table 2
  mass_center_m: 0.1                  # r, assumed (J = m r^2)
  gravity_m_s2: 9.81
  initial_volume_m3: 2.0e-5           # V0, assumed (paper silent)
  dead_length_m: 0.23                 # Table 2
  stroke_m: 0.1016                    # Table 2
  neutral_length_m: 0.28              # l0, Table 2
  moment_arm_m: 0.05                  # assumed: lever perpendicular to the cylinder at phi = 0
  valve_voltage_limit_V: 10.0         # assumed
  joint_angle_limit_rad: 0.6
observer:                             # Table 1, NN-observer
  neurons: 16
  learning_rate: 45.0                 # eta
  damping: 1.5                        # theta
  weight_init_max: 0.3                # W0 ~ U[0, 0.3] (its output gain: nn_output_scale)
  seed: 1
  # sampled-data design (docs/interpretation.md): error poles of the predictor-corrector and an
  # extended lumped-residual state; 0 for disturbance_pole_rad_s gives the observer as printed
  pole_fast_rad_s: 12000.0
  pole_slow_rad_s: 4000.0
  disturbance_pole_rad_s: 4000.0
  disturbance_order: 1
  start_at_rest: true                 # bumpless start: x_v_hat and the residual from the rig at rest (docs/interpretation.md)
controller:                           # Table 1, adaptive controller
  neurons: 256
  adaptation_gain: 100.0              # Gamma
  sigma: 0.02
  # Table 1 prints W0 ~ U[0, 0.2]. Measured (docs/results.md): random initial weights give the NN
  # output random slopes along alpha_1 = -K1 z1 + x_r', i.e. a random extra feedback on z1, and set up
  # a +-20 N oscillation on `paper`; we start from W0 = 0.
  weight_init_max: 0.0
  seed: 2
  K1: 585.0
  K2: 24.0
  nn_enabled: true
  # sampled-data design: flat-output feedforward and the sampled feedback's error poles
  feedforward: flat
  feedback_pole_fast_rad_s: 4000.0
  feedback_pole_slow_rad_s: 600.0
  residual_filter_rad_s: 1500.0       # noise of the observer's residual vs lag the NN learns
loop:
  sample_period_s: 1.0e-3             # 1 kHz, Sec. 4.1
  delay_samples: 1
  plant_integrator: etd4              # ETDRK4: the spool and chamber/leakage poles exact (core/plants.py)
  plant_substeps: 3                   # etd4 at 3: within 8.4e-4 N (eq1) / 1.2e-3 N (two_chamber) of 200 RK4 sub-steps
