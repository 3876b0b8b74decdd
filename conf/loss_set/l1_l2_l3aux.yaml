# No. 7 (PI-MPCS): L1, L2, L3~.
name: l1_l2_l3aux
terms: [L1, L2, L3~]
