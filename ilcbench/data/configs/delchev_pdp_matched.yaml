# Delchev 2012, section 4, Fig. 7b, in the NO-MISMATCH reading: the same experiment as
# configs/delchev_pdp.yaml, except that the controller's Coulomb coefficients equal the
# robot's (f^_c = f_c). An independent reimplementation found that this reading, with A^ on
# the stored previous trial (eq. (10)), u_l the feed-forward only and e'' from the
# dynamics, reproduces the shapes of Figs. 5b, 6a, 6b, 7a and 7b, with an e_0^max below the
# paper's 0.06028 rad. The README's Delchev section gives the numbers ilcbench measured.
#
# Assumptions where the paper is silent: as in delchev_pdp.yaml.
name: delchev_pdp_matched
description: Delchev 2012 final design (Fig. 7b), no Coulomb mismatch (f^_c = f_c)
plant:
  kind: scara
  actual: standard
  model: estimated
  friction: sign
  overrides:
    model: {fc1: 0.0646, fc2: 0.0344}   # the controller knows the robot's Coulomb friction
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
