# Auxiliary states: uniform in the bounding box of the states of D (a superset of the paper's
# convex hull H, see docs/pipeline.md) plus uniform samples in a box H0 around the origin
# with y >= 0. Resampled never: drawn once per run from `seed`.
_target_: pimpcs.learn.auxiliary.AuxSettings
kind: box
n_in: 20000
n_origin: 10000
origin_halfwidth: null   # half-widths of H0 per state; null: the system's (quadrotor: [0.5, 0.5, 0.1, 0.2, 0.2, 0.2])
