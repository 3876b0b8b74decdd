# n uniform initial states in the start box (null: the system's), seeded.
_target_: pimpcs.expert.data.InitialStateSet
kind: random
low: null       # null: the system's start box
high: null
n: 273
seed: 0
