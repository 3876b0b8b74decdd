# Controller No. 1 (benchmark): control loss only.
name: l1
terms: [L1]
