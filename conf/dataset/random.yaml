# n uniform initial states in the paper's initial box, seeded.
_target_: pimpcs.data.InitialStateSet
kind: random
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
n: 273
seed: 0
