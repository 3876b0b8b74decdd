# @package _global_
# Cart-pole on a track (pimpcs/systems/cartpole.py), SI units. Selecting it also selects its
# scenario suite and start states of D (a command-line scenario=[...] or start_states=... still wins).
# (_global_ so that its defaults list can select the scenario suite and the start states.)
defaults:
  - /scenario: [cartpole/nominal, cartpole/ood, cartpole/wind, cartpole/gust, cartpole/mismatch, cartpole/noise, cartpole/actuator_fault, cartpole/lag, cartpole/delay]
  - /start_states: cartpole_grid
dynamics:
  _target_: pimpcs.systems.cartpole.CartPole
  M: 1.0            # kg, cart
  m: 0.1            # kg, pole
  l: 0.5            # m, half-length of the pole
  g: 9.81
  dt_c: 0.05        # s, 20 Hz
  f_max: 10.0       # N, |F| <= f_max
  x_max: 1.0        # m, the track |x| <= x_max (the state constraint)
  goal_x: 0.1       # m, success: |x| <= goal_x and |theta| <= goal_theta, kept to the end
  goal_theta: 0.05  # rad
