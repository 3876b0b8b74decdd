# @package scenario.lag
# First-order actuator lag, time constant 0.05 s.
lag_tau: 0.05
seed: 207
