# A classic ILC study on a linear discrete-time plant, where everything is exact:
# the one-step-ahead law (Wang 1998 (3)) u_{i+1}(k) = u_i(k) + L e_i(k+1) gives the lifted
# error recursion e_{i+1} = (I - P Q) e_i, and `ilcbench check` reports its spectral
# radius (asymptotic convergence) and largest singular value (monotonic convergence).
#
# Plant: a damped second-order system sampled at 10 ms (poles 0.6 +- 0.1i), y = x1.
# Its first Markov parameter C B = 0.2, so L = 3 gives |1 - L C B| = 0.4 (Wang 1998 (4));
# ||I - P Q|| = 0.65 < 1, so the error decreases monotonically.
#
# Transient growth, the classic trap: with poles 0.9 +- 0.2i the same condition holds
# (spectral radius 0.4) but ||I - P Q|| = 37.6. The error first grows, to a peak of
# 2.2e78 at iteration 76, and only then converges (below 1e-6 from iteration 771). The
# default divergence bound (1e3) stops such a run at iteration 3; to follow the whole
# transient, switch the bound off and run long enough (this takes about a second):
#   ilcbench run configs/linear_discrete.yaml 'plant.A=[[0.9,0.2],[-0.2,0.9]]' \
#       'plant.B=[[0.01],[0.1]]' law.gains.L=60 stop.divergence=null iterations=1000
name: linear_discrete
description: one-step-ahead ILC on a linear discrete plant (exact lifted check)
plant:
  kind: linear
  time: discrete
  A: [[0.6, 0.1], [-0.1, 0.6]]
  B: [[0.2], [0.1]]
  C: [[1.0, 0.0]]
reference:
  kind: expression
  position: ["sin(2*pi*t/2)**2"]
grid:
  T: 2.0
  h: 0.01
law:
  kind: one_step
  gains:
    L: 3.0
seed: 0
iterations: 30
