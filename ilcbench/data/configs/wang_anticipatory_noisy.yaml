# Wang 2000, section 5.1 (experiment 1) in the setting of Theorem 4: the same link and
# sampled-data anticipatory law (41)-(42) as configs/wang_anticipatory.yaml, now with a
# bounded state disturbance eta (36), output measurement noise xi (37) and an initial-state
# reset error (Assumption 4'). Theorem 4: the errors converge into bounds proportional to
# b_x0, b_eta and b_xi. Scale all three with overrides, e.g.
#   ilcbench run configs/wang_anticipatory_noisy.yaml noise.output.bound=[2e-3,2e-2]
#
# Assumptions where the paper is silent (besides those of wang_anticipatory.yaml):
# - eta: uniform, fresh each trial, held over each sample; 0 on the angle equation and
#   10 rad/s^2 on the motor acceleration (a torque uncertainty of 0.12 N m);
# - xi: uniform, fresh each trial; 1e-3 rad on the link angle (encoder) and 1e-2 rad/s on
#   the link rate (the paper's "numerical differentiation errors");
# - reset error: uniform, fresh each trial, 1e-2 rad on the motor angle (1e-3 rad at the
#   link), none on the rate.
name: wang_anticipatory_noisy
description: Wang 2000 experiment 1 with disturbance, output noise and reset error (Theorem 4)
plant:
  kind: single_link
  actual: standard
  model: estimated
reference:
  kind: wang_single_link
grid:
  T: 3.0
  h: 0.05
integrator:
  method: rk4
  substeps: 50
law:
  kind: sampled_data
  gains:
    L: [[2.0, 2.0]]      # [l2 on theta_l, l1 on omega_l]: outputs are (theta_l, omega_l)
  saturation: 5.0
  u0: 0.0
feedback:
  kind: none
noise:
  disturbance: {bound: [0.0, 10.0], distribution: uniform, mode: fresh}
  output: {bound: [1.0e-3, 1.0e-2], distribution: uniform, mode: fresh}
  reset: {bound: [1.0e-2, 0.0], distribution: uniform, mode: fresh}
seed: 1
iterations: 40
stop:
  divergence: 100.0
