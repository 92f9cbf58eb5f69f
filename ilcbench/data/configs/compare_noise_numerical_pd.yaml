# Wang 2000, section 2: D-type laws need derivative signals, obtained by numerical
# differentiation, whose noise "can severely reduce the effectiveness" of the law, while
# the anticipatory law (10) uses the error alone. One of three configs that put three laws
# on the same plant under the same measurement noise:
#   configs/compare_noise_anticipatory.yaml   anticipatory (10), Delta = 10 ms
#   configs/compare_noise_p_type.yaml         P-type (8)
#   configs/compare_noise_numerical_pd.yaml   PD-type, rates by numerical differentiation
# This one: PD-type law with numerically differentiated rates (the D part of (35)).
#
# Scale the noise with an override, e.g. noise.output.bound=[2e-3,2e-2]; the README's
# "noise" table lists the error floors and input roughness measured for 0, 0.5, 1, 2 x.
#
# Assumptions: the geared link of configs/wang_anticipatory.yaml on a 5 ms grid (RK4,
# 1 ms steps), u0 = 0, no feedback, no saturation; measurement noise uniform, fresh each
# trial, 1e-3 rad on theta_l and 1e-2 rad/s on omega_l. The pure numerical D-type (35)
# does not converge on this plant even without noise (an acceleration-error law under strong
# damping has a huge transient), so the differentiating law compared is Heinzinger's
# PD-type (Wang 2000 section 2.2 (3)) whose D part uses numerically differentiated outputs.
name: compare_noise_numerical_pd
description: "Wang 2000 section 2 noise comparison: PD-type law with numerically differentiated rates (the D part of (35))"
plant:
  kind: single_link
  actual: standard
  model: estimated
reference:
  kind: wang_single_link
grid:
  T: 3.0
  h: 0.005
integrator:
  method: rk4
  substeps: 5
law:
  kind: pd_type
  gains:
    lp: [[2.0, 2.0]]
    ld: [[0.1, 0.1]]
  derivative: difference     # rates by central differences of the noisy outputs
  interpolation: linear
feedback:
  kind: none
noise:
  output: {bound: [1.0e-3, 1.0e-2], distribution: uniform, mode: fresh}
seed: 0
iterations: 60
stop:
  divergence: 1000.0
