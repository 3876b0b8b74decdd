# DART (Laskey et al. 2017) with domain randomisation of the plant: extra expert rollouts from
# the scenarios' starts under their plant perturbations (mass, inertia, arm, wind, weak rotor,
# lag; no sensor noise or delay, so each label belongs to its state) and Gaussian noise on the
# executed correction; the label is the expert's clean correction.
defaults:
  - plain
  - _self_
scenarios: [nominal, wind, mismatch, rotor_fault, lag, low_fast, ood]
expert_starts: 280
dart_std: [0.3]
