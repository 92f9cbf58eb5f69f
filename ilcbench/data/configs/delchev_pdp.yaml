# Delchev 2012, "Simulation-based design of monotonically convergent iterative learning
# control for nonlinear systems", section 4: the TT3000 SCARA arm (6)-(8) with Table 1's
# standard parameters as the robot and the estimated ones in the controller; model-based
# PD-P learning (2) with L = A^(q) and computed-torque feedback (3).
#
# As in the paper: reference (9) on [0, 2 pi], u0 = 0, q(0) = q_d(0) = 0, the final design
# Kp = 1, Kv = 8 (feedback), Lp = 2, Lv = 8 (learning), 40 iterations (Fig. 7b).
#
# This is the LITERAL reading: Table 1 as printed, so the controller's Coulomb friction
# (8.13e-2, 5.51e-2 N m) differs from the robot's (6.46e-2, 3.44e-2 N m). The net Coulomb
# term then switches where the joints reverse, which a time-indexed feed-forward cannot
# follow; configs/delchev_pdp_matched.yaml is the reading without that mismatch. The
# README's Delchev section gives the numbers of both beside the paper's.
#
# Assumptions where the paper is silent:
# - step h = 1 ms (rounded so that N = T/h is whole: 6283 intervals), classic RK4, one
#   step per sample ("the accuracy of the Runge-Kutta method ... is 1.0e-6");
# - A^ is evaluated on the stored previous trial (eq. (10)); e'' from the dynamics;
# - the feed-forward is interpolated linearly between samples;
# - u_l is the feed-forward only (the feedback u_c is recomputed on line every trial).
name: delchev_pdp
description: Delchev 2012 final design (Fig. 7b), literal Table 1 (Coulomb mismatch)
plant:
  kind: scara
  actual: standard
  model: estimated
  friction: sign
reference:
  kind: delchev
grid:
  T: 6.283185307179586
  h: 0.001                 # T/h = 6283.19: N = 6283 samples, h = 1.00003 ms (T/N)
integrator:
  method: rk4
  substeps: 1
law:
  kind: model_based_pdp
  gains: {lp: 2.0, lv: 8.0}
  inertia_at: previous
  derivative: exact
  interpolation: linear
feedback:
  kind: computed_torque
  kp: 1.0
  kv: 8.0
seed: 0
iterations: 40
stop:
  divergence: 100.0
