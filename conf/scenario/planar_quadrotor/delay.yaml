# @package scenario.delay
# One control period (50 ms) between measurement and action.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
delay: 1
seed: 108
