# No. 4: L1, L2, L3.
name: l1_l2_l3
terms: [L1, L2, L3]
