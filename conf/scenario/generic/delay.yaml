# @package scenario.delay
# Any system: one control period between measurement and action.
delay: 1
seed: 304
