# A user plugin plant (examples/damped_pendulum.py) with the anticipatory law (10):
#   PYTHONPATH=examples ilcbench run examples/pendulum.yaml
name: pendulum_plugin
description: example plugin plant with the anticipatory law
plant:
  kind: "damped_pendulum:DampedPendulum"
  actual: standard
  model: estimated
reference:
  kind: expression
  position: ["0.5*(1 - cos(pi*t/2))"]
grid:
  T: 2.0
  h: 0.01
integrator:
  method: rk4
  substeps: 2
law:
  kind: anticipatory
  delta: 0.05
  gains:
    L: [[2.0, 1.0]]
  saturation: 20.0
feedback:
  kind: pd
  kp: 5.0
  kv: 1.0
iterations: 20
