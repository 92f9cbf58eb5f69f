# Wang 2000, "On D-type and P-type ILC designs and anticipatory approach", section 5.1
# (experiment 1): a DC motor drives a single link through a gear; the sampled-data
# anticipatory law (41)-(42) with saturation learns the motor torque.
#
# As in the paper: T = 3 s, Delta = 50 ms (samples k = 0..60), reference (55),
# L = [l1, l2] = [2, 2] on (rate error, position error) (eq. (59)), u0 = 0, no feedback.
#
# Assumptions where the paper is silent (see ilcbench/plants/single_link.py):
# - plant parameters: "all parameters are unknown"; the `standard` set is a plausible
#   lab link (n J = 0.12 kg m^2, back-EMF damping 0.25 N m s/rad) for which condition
#   (43) holds with rho = 0.17 and the error falls by orders of magnitude in a few trials;
# - saturation sigma = 5 N m (the reference needs up to ~2.4 N m, Assumption 1: b_ud < sigma);
# - the continuous plant is integrated with RK4 at 1 ms (50 steps per sample);
# - the starting position: the paper says "vertically upwards" but (53) is a hanging
#   pendulum; the equation is implemented as printed.
name: wang_anticipatory
description: Wang 2000 experiment 1, sampled-data anticipatory ILC (42) on the geared link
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
seed: 0
iterations: 30
stop:
  divergence: 100.0
