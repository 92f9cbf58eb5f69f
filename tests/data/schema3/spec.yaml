# Resolved spec written by ilcbench 0.1.0 from "configs/wang_discrete.yaml"
# override: "iterations=3"
# `ilcbench run <this file>` reproduces the run bit for bit.

name: wang_discrete
description: Wang 1998 experiment, one-step-ahead ILC (3) on the Euler-discretised
  link
plant:
  kind: single_link_discrete
  actual: standard
  model: estimated
  overrides: {}
  x0: null
reference: {kind: wang_single_link, rate: euler}
grid: {T: 3.0, h: 0.05, N: null}
integrator: {method: euler, substeps: 1}
law:
  kind: one_step
  saturation: null
  interpolation: hold
  u0: 0.0
  filter: null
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
metrics: {channels: null, monotone_tolerance: 1.0e-06, monotone_on: max}
storage: {trajectories: all, every: 10, compression: none}
sweep: null
safety: null
