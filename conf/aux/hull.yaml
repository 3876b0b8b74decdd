# Auxiliary states inside the convex hull H of the states of D: random convex combinations
# of `hull_k` states of D (Dirichlet weights), plus the H0 samples around the origin.
_target_: pimpcs.learn.auxiliary.AuxSettings
kind: hull
n_in: 20000
n_origin: 10000
hull_k: 3
origin_halfwidth: null   # half-widths of H0 per state; null: the system's (quadrotor: [0.5, 0.5, 0.1, 0.2, 0.2, 0.2])
