# No. 5: L1, L3.
name: l1_l3
terms: [L1, L3]
