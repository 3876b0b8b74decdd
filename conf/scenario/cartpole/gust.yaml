# @package scenario.gust
# A mean push plus an Ornstein-Uhlenbeck gust (std 1 N, correlation time 0.5 s).
wind: [0.2]
gust_std: 1.0
gust_tau: 0.5
seed: 203
