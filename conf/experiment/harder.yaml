# @package _global_
# The harder suite: perturbations at the magnitudes a real vehicle meets (a payload's +-20% and
# +-30% mass, a 0.5 N wind, a 15% rotor loss, a 50 ms delay), beside the nominal task and the
# sensor noise that an observer must not amplify.
#   python -m pimpcs.experts +experiment=harder                 (the MPC experts side by side)
#   python -m pimpcs +experiment=harder expert=offset_free      (a surrogate of the offset-free expert)
defaults:
  - override /scenario: [planar_quadrotor/nominal, planar_quadrotor/heavy_20, planar_quadrotor/light_20, planar_quadrotor/heavy_30, planar_quadrotor/light_30, planar_quadrotor/strong_wind, planar_quadrotor/rotor_loss, planar_quadrotor/delay, planar_quadrotor/noise]
  - _self_

tracking:
  experiment: harder
