# DAgger (Ross et al. 2011): train, roll the surrogate out under training-time perturbations
# drawn from these scenarios (domain randomisation; seeds of their own, never a val/test seed),
# label every visited state with a warm-started MPC solve, add them to D, retrain.
defaults:
  - plain
  - _self_
scenarios: [nominal, wind, mismatch, noise, rotor_fault, lag, low_fast, ood]
rounds: 3
starts_per_round: 120
stride: 2
round_epochs: 50
