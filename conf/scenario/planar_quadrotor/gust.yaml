# @package scenario.gust
# Gusty wind: a mean lateral force plus an Ornstein-Uhlenbeck gust on both axes
# (std 0.4 N, correlation time 0.5 s).
wind: [0.2, 0.0]
gust_std: 0.4
gust_tau: 0.5
seed: 103
