# @package scenario.lag
# Actuator dynamics: the rotor thrusts follow the command through a first-order lag (tau 0.1 s,
# two control periods).
lag_tau: 0.1
seed: 107
