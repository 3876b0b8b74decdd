# No. 3: L1, L2, L3, L4 (Lyapunov and feasibility on the states of D only).
name: l1_l2_l3_l4
terms: [L1, L2, L3, L4]
