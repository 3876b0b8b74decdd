# @package _global_
# Planar quadrotor of the paper (SI units). Thrust limits are per rotor, on the total thrust.
# Selecting it selects its scenario suite (conf/scenario/planar_quadrotor) and D's start states
# (the paper's grid); a command-line scenario=[...] or start_states=... still wins.
defaults:
  - /scenario: [planar_quadrotor/nominal, planar_quadrotor/ood, planar_quadrotor/wind, planar_quadrotor/gust, planar_quadrotor/mismatch, planar_quadrotor/noise, planar_quadrotor/rotor_fault, planar_quadrotor/lag, planar_quadrotor/delay, planar_quadrotor/low_fast]
  - /start_states: grid
dynamics:
  _target_: pimpcs.systems.planar_quadrotor.PlanarQuadrotor
  m: 0.486         # kg
  L: 0.25          # m, half-length
  J: 0.00383       # kg m^2
  g: 9.81          # m/s^2
  dt_c: 0.05       # s, zero-order-hold control period (20 Hz)
  u_min: 0.0       # N per rotor
  u_max_factor: 2.0  # u_max = 2 m g per rotor (thrust-to-weight 4)
  stab_q: [10.0, 1.0, 1.0, 0.5]  # stabilizer LQR weights on [theta, xdot, ydot, thetadot]
  stab_r: 10.0
