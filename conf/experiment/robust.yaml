# @package _global_
# The robust recipe (README, "Robust surrogates"): DAgger under domain randomisation with the
# L1 + L3~ loss (Table I No. 8), the paper's 312-parameter MLP.
#   python -m pimpcs +experiment=robust                      (one run, ~10 min with a warm cache)
#   python -m pimpcs +experiment=robust -m seed=0,1,2,3,4    (5 seeds, one parent run, report)
# Why this mix (validation split; the measurements that chose it: CHANGELOG.md, "the robust
# recipe"): DAgger is what makes the surrogate robust (expert labels on the states the learner
# visits under the scenarios' perturbations); L1 + L3~ rather than L1 alone (the Lyapunov term
# on the auxiliary states near the goal removes L1's tilt limit cycle under actuator lag); no
# L2 (its Euler one-step model is off on the fast, tilted states DAgger adds and pulls the fit
# away from the labels).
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
