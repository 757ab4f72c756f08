/**:
  ros__parameters:
    plant:
      bulk_modulus_Pa: 1517000000.0
      density_kg_m3: 830.4
      supply_pressure_Pa: 5500000.0
      area_A_m2: 0.000325
      area_B_m2: 0.00021
      flow_gain_m3_per_s_A: 0.0182
      valve_gain_A_per_V: 0.00154
      valve_time_constant_s: 0.0035
      flow_pressure_coeff_m3_per_s_Pa: 2.0e-11
      leakage_m3_per_s_Pa: 2.0e-14
      viscous_friction_N_s_per_m: 10000.0
      coulomb_friction_N: 4.0
      coulomb_smoothing_m_per_s: 0.001
      mass_kg: 40.0
      mass_center_m: 0.1
      gravity_m_s2: 9.81
      initial_volume_m3: 2.0e-05
      dead_length_m: 0.23
      stroke_m: 0.1016
      neutral_length_m: 0.28
      moment_arm_m: 0.05
      valve_voltage_limit_V: 10.0
      joint_angle_limit_rad: 0.6
    observer:
      neurons: 16
      learning_rate: 45.0
      damping: 1.5
      weight_init_max: 0.3
      seed: 1
      pole_fast_rad_s: 12000.0
      pole_slow_rad_s: 4000.0
      disturbance_pole_rad_s: 4000.0
      disturbance_order: 1
      nn_output_scale: 0.0
      force_range_N: 400.0
      residual_learning_rate: 0.0
      residual_dead_zone_N_s: 100.0
      residual_weight_max: 100.0
      residual_velocity_range_m_s: 0.0
      residual_spool_range_A: 0.0
      residual_memory_s: 0.0
      residual_rls_p0: 100.0
      measurement_noise_std_N: 0.0
      disturbance_walk: 10000.0
      start_at_rest: true
    controller:
      neurons: 256
      adaptation_gain: 100.0
      sigma: 0.02
      weight_init_max: 0.0
      nn_enabled: true
      seed: 2
      K1: 585.0
      K2: 24.0
      feedback_pole_fast_rad_s: 4000.0
      feedback_pole_slow_rad_s: 600.0
      feedforward: flat
      residual_filter_rad_s: 1500.0
      spool_range_A: 0.0154
      alpha_range_N_s: 8000.0
      nn_weight_radius_V: 0.1
      nn_dead_zone_N: 0.15
      nn_error_filter_rad_s: 0.0
      nn_input_error_clip_N: 10.0
      nn_delay_compensation: true
      oscillation_step_N: 2.0
      oscillation_swing_N: 2.0
      oscillation_min_hz: 40.0
      oscillation_window_s: 0.05
      robust_fallback: true
      fallback_pole_fast_rad_s: 500.0
      fallback_pole_slow_rad_s: 286.0
      fallback_residual_filter_rad_s: 500.0
      fallback_nn_relearn: true
      nn_freeze_decay_s: 0.05
      residual_regression_memory_s: 2.0
      residual_regression_order: 1
      residual_regression_prior_ratio: 10.0
      residual_regression_gate_N: 1.0
      gain_adaptation: true
      gain_memory_s: 1.0
      gain_initial: 1.0
      gain_min: 1.0
      gain_max: 20.0
      gain_smoothing_s: 0.02
      gain_filter_hz: 10.0
      gain_prior: 10.0
      design_tau_factor: 0.52
      gain_regressors: tied
      leakage_schedule: true
      leakage_gain_floor: 0.5
      leakage_max_factor: 16.0
      leakage_grid_ratio: 1.25
      leakage_hysteresis: 0.3
      leakage_start_s: 0.05
      hold_detect_s: 0.05
      hold_band_N: 0.5
      hold_velocity_m_s: 0.005
      hold_pole_fast_rad_s: 3000.0
      hold_pole_slow_rad_s: 300.0
      hold_residual_filter_rad_s: 30.0
      hold_adaptation_gain: 20.0
      hold_blend_s: 0.02
    pid:
      tuning: simc
      closed_loop_time_constant_s: 0.0
      kp_V_per_N: 0.0025
      ti_s: 0.0035
      td_s: 0.0
      feedforward: true
    loop:
      sample_period_s: 0.001
      delay_samples: 1
      plant_substeps: 3
      plant_integrator: etd4
      eval_start_s: 1.0
      start_blend_s: 0.2
      start_blend_min_N: 1.0
      start_blend_min_rate_N_s: 100.0
    sensors:
      pressure_noise_std_Pa: 0.0
      pressure_range_Pa: 21000000.0
      adc_bits: 0
      seed: 7
bag_recorder:
  ros__parameters:
    output_dir: /work/main/bags/fault_estop
    topics:
    - lepex/measurement
    - lepex/sim_truth
    - lepex/estimate
    - lepex/reference
    - lepex/valve_command
    - /diagnostics
    topic_types:
    - lepex/measurement:sensor_msgs/msg/JointState
    - lepex/sim_truth:sensor_msgs/msg/JointState
    - lepex/estimate:sensor_msgs/msg/JointState
    - lepex/reference:trajectory_msgs/msg/JointTrajectory
    - lepex/valve_command:sensor_msgs/msg/JointState
    - /diagnostics:diagnostic_msgs/msg/DiagnosticArray
    rt_priority: 0
    nice: 0
rbf_observer:
  ros__parameters:
    scenario: paper
    rt_priority: 0
    nice: 0
force_reference:
  ros__parameters:
    reference: sine:amplitude_N=200,frequency_hz=1.5,phase_rad=0,offset_N=0
    rt_priority: 0
    nice: 0
force_controller:
  ros__parameters:
    scenario: paper
    controller_kind: adaptive
    rt_priority: 0
    nice: 0
hydraulic_driver:
  ros__parameters:
    backend: sim
    scenario: paper
    mode: lockstep
    duration_s: 2.5
    command_timeout_s: 0.02
    autostart: true
    min_measurement_readers: 5
    rt_priority: 0
    nice: 0
