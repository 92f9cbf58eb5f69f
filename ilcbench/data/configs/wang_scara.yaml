# Wang 2000, section 5.2 (experiment 2): joints 2 and 3 of the SEIKO TT3000 SCARA robot,
# PD feedback (63) plus the sampled-data anticipatory law (42) learning the feed-forward.
#
# As in the paper: PD gains kp = kv = 50 on both joints, Delta = 0.02 s,
# L = diag[lp2, lv2, lp3, lv3] = diag[60, 6, 37.5, 1.25], y = (th2, th2', th3, th3') (62),
# desired rates of section 5.2 with th_2d(0) = 0.5 rad, th_3d(0) = 1.786 rad.
#
# Assumptions where the paper is silent or garbled:
# - dynamics: Delchev 2012's (alpha, beta, chi) model of the same robot (its Table 1
#   standard set as the robot, estimated set as the model), because (61) has index typos;
#   Wang's joints 2 and 3 are q1 and q2 here;
# - gear ratios n2 = n3 = 1 (unknown in the paper): the outputs are joint angles and rates;
# - "diag[60, 6, 37.5, 1.25]" maps 4 outputs to 2 inputs, so it is read per joint:
#   joint 2's torque learns from (th2, th2') with (60, 6), joint 3's from (th3, th3') with
#   (37.5, 1.25);
# - the velocity profile as printed jumps at 300/f; its middle segment is read as the mirror
#   image of the first (ilcbench/references.py, wang_scara), f = 244 Hz;
# - trial length T = 8.74 s: about 600/f + 2 pi (one period of the cosine segment),
#   rounded to the 0.02 s grid; the paper gives none;
# - PD feedback acts continuously (RK4 at 1 ms); the robot's 244 Hz loop is not modelled;
# - no saturation (the paper names none).
name: wang_scara
description: Wang 2000 experiment 2, PD feedback + sampled-data anticipatory ILC on the TT3000
plant:
  kind: scara
  actual: standard
  model: estimated
  outputs: positions_velocities
reference:
  kind: wang_scara
  f: 244.0
  theta0: [0.5, 1.786]
grid:
  T: 8.74
  h: 0.02
integrator:
  method: rk4
  substeps: 20
law:
  kind: sampled_data
  gains:
    L: [[60.0, 6.0, 0.0, 0.0],      # joint 2 torque <- (th2, th2')
        [0.0, 0.0, 37.5, 1.25]]     # joint 3 torque <- (th3, th3')
feedback:
  kind: pd
  kp: 50.0
  kv: 50.0
seed: 0
iterations: 30
stop:
  divergence: 100.0
