# No. 6: L1, L2, L3~, L4~ (Lyapunov and feasibility on D plus the auxiliary states).
name: l1_l2_l3aux_l4aux
terms: [L1, L2, L3~, L4~]
