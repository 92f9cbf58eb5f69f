# A servo with feedback: a two-mass drive (motor Jm, flexible coupling k, c, load Jl), torque
# to load angle
#     G(s) = (c s + k) / (s^2 (Jm Jl s^2 + c (Jm + Jl) s + k (Jm + Jl)))
# with Jm = 5e-4 kg m^2, k = 50 N m/rad, c = 0.1 N m s/rad, under a PID with a filtered
# derivative C(s) = 1.0 + 3.0/s + 0.08 s/(0.001 s + 1) (crossover 34 rad/s, phase margin 67
# deg, the resonance at 50-56 Hz well damped), sampled at 500 Hz with a zero-order hold. The
# learning signal is added to the torque. Model mismatch on the load inertia: the plant has
# Jl = 2.6e-3 kg m^2, every model-based law believes 2.0e-3 (30 % less).
#
# The law here is Q-filtered ILC; its sweep: section runs every new law on the same loop
# (`ilcbench sweep configs/servo_two_mass.yaml`); the README compares them.
name: servo_two_mass
description: two-mass servo under PID feedback, load inertia mismatch, the modern laws
plant:
  kind: transfer_function
  num: [0.1, 50.0]
  den: [1.3e-6, 3.1e-4, 0.155, 0.0, 0.0]          # Jl = 2.6e-3 (the real load)
  model_num: [0.1, 50.0]
  model_den: [1.0e-6, 2.5e-4, 0.125, 0.0, 0.0]    # Jl = 2.0e-3 (what the laws believe)
  h: 0.002
  controller: {num: [0.081, 1.003, 3.0], den: [0.001, 1.0, 0.0]}
  inject: input
  inputs: [torque]
  outputs: [load angle]
  units: {torque: N m, load angle: rad}
reference:
  kind: expression
  position: ["0.5*(1 - cos(pi*t))"]                # 0 -> 1 rad, at rest at both ends
grid: {T: 1.0, h: 0.002}
law:
  kind: q_filtered
  gains: {L: 1.0}
  lookahead: 20                                    # 40 ms: the loop's phase lag
  filter: {cutoff: 10.0, order: 4, phase: zero, ends: even}
iterations: 10
sweep:
  grid:
    law:
      - {kind: one_step, gains: {L: 0.5}}
      - {kind: q_filtered, gains: {L: 1.0}, lookahead: 20, filter: {cutoff: 10.0, order: 4, ends: even}}
      - {kind: norm_optimal, weights: {error: 1.0, change: 1.0e-4}}
      - {kind: gradient, beta: 1.0}
      - {kind: model_free_gradient, beta: 1.0}
      - {kind: inverse_model, alpha: 1.0, regularisation: 1.0e-4, filter: {cutoff: 20.0, order: 4, ends: even}}
