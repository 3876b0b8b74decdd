# No. 8: L1, L3~.
name: l1_l3aux
terms: [L1, L3~]
