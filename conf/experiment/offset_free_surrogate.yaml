# @package _global_
# A surrogate of the offset-free expert that carries its disturbance estimate
# (pimpcs.systems.augmented): the network maps (s, d_hat) to the correction, D holds the
# expert's rollouts on the disturbed model s' = f(s, u) + E d with d drawn per trajectory from
# |d_i| <= disturbance_bound_i (known to the expert there), and at run time the expert's own
# observer supplies d_hat from the measured states. Evaluated on the harder suite (test split):
#   python -m pimpcs +experiment=offset_free_surrogate
# The bounds cover what the harder suite asks of the offset-free expert: a +-30% mass is
# -2.3..+4.2 m/s^2 on y', a 0.5 N wind ~1 m/s^2 on x', a 15% rotor loss ~23 rad/s^2 on theta'.
defaults:
  - override /expert: offset_free
  - override /start_states: random
  - override /scenario: [planar_quadrotor/nominal, planar_quadrotor/heavy_20, planar_quadrotor/light_20, planar_quadrotor/heavy_30, planar_quadrotor/light_30, planar_quadrotor/strong_wind, planar_quadrotor/rotor_loss, planar_quadrotor/delay, planar_quadrotor/noise]
  - _self_

learner:
  inputs: disturbance
  disturbance_bound: [1.5, 5.0, 30.0]   # x', y', theta' (m/s^2, m/s^2, rad/s^2)

start_states:
  n: 600        # random (s0, d) in the start box x the disturbance box

tracking:
  experiment: offset_free_surrogate
