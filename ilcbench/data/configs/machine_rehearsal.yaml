# ILC on a machine, rehearsed: a servo axis (position y [mm] from a voltage u [V]) whose
# trials run outside ilcbench. The controller believes the model below; the rehearsal's
# "machine" has 10 % more gain, a 3 ms transport delay, a 1 kHz log on its own clock
# (starting 12.5 s into its day, jittered by 20 us) and output noise. The rig logs a
# trigger line, high while the trial runs: the trial's start on the log's clock.
#
#   ilcbench session rehearse configs/machine_rehearsal.yaml --out results/rig
#   ilcbench session start configs/machine_rehearsal.yaml --out results/rig   # the real one
#   ilcbench session record results/rig LOG.csv --note "first trial"
name: machine_rehearsal
description: inverse-model ILC of a servo axis on a machine, with safety gates
plant:
  kind: external
  inputs: [u]
  outputs: [y]
  units: {u: V, y: mm}
  log: {trigger: trigger}     # where the trial starts on the log's clock
  model:
    kind: transfer_function
    num: [25.0]
    den: [1.0, 7.0, 25.0]
    h: 0.01
  rehearsal:
    plant: {kind: transfer_function, num: [27.5], den: [1.0, 7.0, 25.0], h: 0.01}
    rate: 1000.0
    delay: 0.003
    clock_offset: 12.5
    jitter: 2.0e-5
    noise: 1.0e-4
reference:
  kind: expression
  position: ["0.5*(1 - cos(pi*t))"]
grid: {T: 2.0, h: 0.01}
law:
  kind: inverse_model
  alpha: 0.5
  filter: {cutoff: 5.0}
iterations: 12
safety:
  amplitude: 3.0        # |u| <= 3 V: clipped
  rate: 200.0           # |du/dt| <= 200 V/s: clipped
  change: 1.5           # |u_{k+1} - u_k| <= 1.5 V: refused
  output: 1.5           # the model's predicted |y| <= 1.5 mm: refused
  growth: 3.0           # e^max tripled: refused unless --force
