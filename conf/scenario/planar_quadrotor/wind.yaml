# @package scenario.wind
# A steady lateral wind: constant horizontal force on the airframe (0.2 N = 0.4 m/s^2, about
# a 2.4 degree lean to hold position; well inside the thrust margin).
wind: [0.2, 0.0]
seed: 102
