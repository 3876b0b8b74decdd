# @package scenario.delay
# One control period (50 ms) between measurement and action.
delay: 1
seed: 108
