# The cure of learning_transient.yaml: the same plant and lookahead, with a zero-phase
# Butterworth Q filter (order 8) whose cut-off, 2.0 Hz, is read off the band where the
# frequency test of the unfiltered law fails (2.0 Hz to Nyquist). Now sup|Q(1 - zG)| = 0.887
# < 1 at every frequency: the error falls from 1.0 to 0.0334 at iteration 14 and stays at a
# floor of 0.0339 (the part of the reference's error Q keeps from being learned), for 3000
# iterations. Zero-phase filtering is filtfilt with even extension at the trial's ends
# (`ends: even`); scipy's default odd extension measured a floor of 0.16 here.
name: learning_transient_q
description: Q-filtered ILC cures the learning transient
plant:
  kind: transfer_function
  num: [12047.2]
  den: [1.0, 45.8, 1694.6, 12047.2]
  h: 0.01
reference:
  kind: expression
  position: ["sin(pi*t)**2"]
grid: {T: 1.0, h: 0.01}
law:
  kind: q_filtered
  gains: {L: 1.0}
  lookahead: 1
  filter: {cutoff: 2.0, order: 8, phase: zero, ends: even}
iterations: 3000
stop: {divergence: null}
storage: {trajectories: every, every: 100}
