# @package scenario.strong_wind
# A steady lateral wind of 0.5 N (1.0 m/s^2, a 6 degree lean to hold position) with a light
# gust (std 0.1 N).
wind: [0.5, 0.0]
gust_std: 0.1
gust_tau: 0.5
seed: 114
