# @package scenario.lag
# Actuator dynamics: the rotor thrusts follow the command through a first-order lag (tau 0.1 s,
# two control periods).
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
lag_tau: 0.1
seed: 107
