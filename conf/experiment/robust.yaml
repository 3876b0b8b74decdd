# @package _global_
# The robust recipe (README, "Robust surrogates"): DAgger under domain randomisation with the
# L1 + L3~ loss (Table I No. 8), the paper's 312-parameter MLP.
#   python -m pimpcs +experiment=robust                      (one run, ~10 min with a warm cache)
#   python -m pimpcs +experiment=robust -m seed=0,1,2,3,4    (5 seeds, one parent run, report)
# Why this mix, measured on the validation split (seed 0):
# - DAgger is what makes the surrogate robust: on the paper's D alone No. 7 lands none of the
#   rotor_fault or low_fast episodes; with 3 rounds of expert labels on the states the learner
#   visits under the scenarios' perturbations, No. 1 and No. 8 land all of them.
# - L1 + L3~ rather than L1 alone: L1 alone falls into a tilt limit cycle under actuator lag
#   (0.00 success, hovering at y = 0.8 m, theta +-0.3 rad); the Lyapunov term on the auxiliary
#   states near the goal removes it (1.00).
# - no L2: its Euler one-step model is off by about one one-step increment on the fast, tilted
#   states DAgger adds; at w2 = 1000 it pulls the fit away from the labels (No. 7 + DAgger:
#   L1 0.20 instead of ~1e-4; rotor_fault 0.56, mismatch 0.78), at w2 = 10 still 0.56 / 0.90.
# The recipe was chosen with the paper's loss forms: they stay pinned here (loss_forms=paper).
defaults:
  - override /controller: no8
  - override /data: dagger
  - override /loss_forms: paper
  - override /hydra/launcher: joblib

hydra:
  launcher:
    n_jobs: 2
  callbacks:
    mlflow_sweep:
      _target_: pimpcs.runs.sweep.MLflowSweepCallback
  sweep:
    dir: multirun/robust/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-seed${seed}

tracking:
  experiment: robust
  tags:
    recipe: robust   # its column in the peers' table (python -m pimpcs.peers.table)
