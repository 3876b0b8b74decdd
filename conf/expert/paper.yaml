# The paper's regime: no y >= 0 constraint and an aggressive landing cost (heavy height weight,
# cheap vertical speed and inputs). Every landing overshoots 5-7 cm below the ground before it
# settles at y = 0, so about a fifth of the tuples of D have a successor with y < 0: the
# "infeasible samples" the paper blames for its low safe rates (filters: data.filter).
defaults:
  - nmpc
  - _self_
q: [1.0, 20.0, 10.0, 1.0, 0.5, 0.5]
r: [0.5, 0.5]
state_constraints: false
