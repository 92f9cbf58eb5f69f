# Wang 1998, "Convergence and robustness of discrete time nonlinear systems with iterative
# learning control", section 3: the geared single link, Euler-discretised with the sample
# interval Delta = 50 ms (eqs. (23)-(26)), learning with the one-step-ahead law (3)/(27).
#
# As in the paper: Delta = 50 ms, N = {0, 1, ..., 60} (T = 3 s), reference (28),
# L = [l1, l2] = [2, 2] on (rate error, position error), u0 = 0, no feedback.
#
# Assumptions where the paper is silent:
# - plant parameters: the same documented `standard` set as Wang 2000's experiment 1
#   (ilcbench/plants/single_link.py); condition (4) then reads |1 - l1 Delta/(n J)| = 0.17;
# - eq. (23) is printed with a garbled sign; the plant is derived from (21) by one forward
#   Euler step per sample instead (single_link_discrete);
# - eq. (26) prints A(k) = -(1/n) I; the output map (22)/(25) is y = x/n, which is used;
# - the desired link rate is not given; `rate: euler` takes the forward difference of (28),
#   the one rate the Euler plant can follow, so the target set (A1) is reachable.
name: wang_discrete
description: Wang 1998 experiment, one-step-ahead ILC (3) on the Euler-discretised link
plant:
  kind: single_link_discrete
  actual: standard
  model: estimated
reference:
  kind: wang_single_link
  rate: euler
grid:
  T: 3.0
  h: 0.05
law:
  kind: one_step
  gains:
    L: [[2.0, 2.0]]      # [l2 on theta_l, l1 on omega_l]
feedback:
  kind: none
seed: 0
iterations: 30
stop:
  divergence: 100.0
