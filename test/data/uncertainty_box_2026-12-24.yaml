# The uncertainty box as shipped until 2026-12-24 (the issue's ranges as factors on robust_kinematic's own
# model errors): the campaign samples test_safe_adaptation names (20, 8) are draws of this box (seed 1, 32).
# The uncertainty box of issue 13 for `lepex campaign` (format: docs/campaign.md).
#
#   lepex campaign --config config/paper_rig.yaml --box config/uncertainty_box.yaml --samples 128 --seed 1 \
#       --json campaign.json --markdown campaign.md
#
# model_scale: factors on the observer's and controller's model (as --model-scale), COMPOSED with the
#   scenario's own model_scale: on `robust` (beta 0.8, Kq 1.15, tau 1.2, Kc and leakage 0.5) the model/truth
#   ratios are beta 0.4-1.2, Kq 0.81-1.73, Kc 0.125-2, tau 0.84-2.4, k_s 0.7-1.3.
# truth_scale: factors on the plant truth, the model keeps the configured value (as --truth-set
#   FIELD=configured value x factor): a limb 0.5-3x as heavy as the model's 40 kg.
# truth_set: values of the plant truth (as --truth-set): the piston's Coulomb friction 4-304 N, i.e.
#   0-300 N more than the 4 N the model knows (unmodelled).
# robust_kinematic: robust's two-chamber truth, model errors and 16-bit noisy pressure sensors, with the joint
# sensed as on the rig (angle/position channels, x_c' and x_c'' by the constant-jerk filter): the mass and
# friction drawn below make the joint model's x_c'' (what `robust` uses) wrong (docs/results.md)
scenario: robust_kinematic
duration_s: 10.0          # per run (--duration overrides)
threshold_N: 2.0          # success: max |error| <= this (--threshold overrides)
model_scale:
  bulk_modulus_Pa:                 {range: [0.5, 1.5], dist: uniform}
  flow_gain_m3_per_s_A:            {range: [0.7, 1.5], dist: uniform}        # Kq
  flow_pressure_coeff_m3_per_s_Pa: {range: [0.25, 4.0], dist: log-uniform}  # Kc
  leakage_m3_per_s_Pa:             {range: [0.25, 4.0], dist: log-uniform}  # Cin + Cec
  valve_time_constant_s:           {range: [0.7, 2.0], dist: log-uniform}   # tau
  valve_gain_A_per_V:              {range: [0.7, 1.3], dist: uniform}        # k_s
truth_scale:
  mass_kg:                         {range: [0.5, 3.0], dist: log-uniform}
truth_set:
  coulomb_friction_N:              {range: [4.0, 304.0], dist: uniform}
references:               # one per sample, uniformly ('scenario': the scenario's 200 sin(3 pi t) N)
  - scenario
  - multisine             # 120 sin(2 pi 1.2 t) + 60 sin(2 pi 3.1 t) N
  - gait                  # 250 N peak, 0.9 Hz
noise_seeds: [1, 1000]    # sensors.seed per sample, uniformly from these integers
