# Resolved spec written by ilcbench 0.1.0 from configs/wang_anticipatory.yaml
# with overrides: iterations=3
# `ilcbench run <this file>` reproduces the run bit for bit.

name: wang_anticipatory
description: Wang 2000 experiment 1, sampled-data anticipatory ILC (42) on the geared
  link
plant:
  kind: single_link
  actual: standard
  model: estimated
  overrides: {}
  x0: null
reference: {kind: wang_single_link}
grid: {T: 3.0, h: 0.05, N: null}
integrator: {method: rk4, substeps: 50}
law:
  kind: sampled_data
  saturation: 5.0
  interpolation: null
  u0: 0.0
  gains:
    L:
    - [2.0, 2.0]
feedback: {kind: none}
noise:
  disturbance: {bound: 0.0, distribution: uniform, mode: fresh}
  output: {bound: 0.0, distribution: uniform, mode: fresh}
  reset: {bound: 0.0, distribution: uniform, mode: fresh}
seed: 0
iterations: 3
stop: {tolerance: null, divergence: 100.0}
metrics: {channels: null}
