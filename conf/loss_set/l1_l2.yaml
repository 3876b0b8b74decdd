# No. 2: control + discrete dynamics residual.
name: l1_l2
terms: [L1, L2]
