# The learning transient, the classic trap of ILC (Longman 2000; Bristow, Tharayil & Alleyne
# 2006, section 3): a third-order plant a/(s+a) * w^2/(s^2 + 2 z w s + w^2), a = 8.8 rad/s,
# w = 37 rad/s, z = 0.5, sampled at 100 Hz with a zero-order hold, a one-second trial, and
# P-type learning with a one-sample lookahead and gain 1 (Wang 1998's one-step law).
#
# The lifted spectral radius is 0.998 < 1, so the iteration converges - eventually. But the
# frequency test sup|1 - z G(z)| = 1.237 > 1 fails from 2.0 Hz to Nyquist (`ilcbench check`
# draws it): the error first falls (1.0 -> 0.066 at iteration 6), then the high frequencies
# grow, to about 1e27 by iteration 3000 (measured; see the README). The cure is
# learning_transient_q.yaml: a zero-phase Q filter with its cut-off at the failing band.
name: learning_transient
description: P-type ILC with lookahead on a third-order plant - the learning transient
plant:
  kind: transfer_function
  num: [12047.2]                      # a w^2 = 8.8 * 37^2
  den: [1.0, 45.8, 1694.6, 12047.2]   # (s + a)(s^2 + 2 z w s + w^2)
  h: 0.01
reference:
  kind: expression
  position: ["sin(pi*t)**2"]
grid: {T: 1.0, h: 0.01}
law:
  kind: one_step
  gains: {L: 1.0}
iterations: 3000
stop: {divergence: null}             # follow the transient (the default bound stops it)
storage: {trajectories: every, every: 100}
