# @package _global_
# The paper's printed forms of L2-L4 (loss_forms=paper) with L2 in increment units: each state
# component of the residual divided by the std of its one-step increment over D
# (train.l2_scaling: increments, the project's default scaling). Not the paper exactly: in the
# paper's physical units w2 = 1000 makes L2 dominated by the tilt rate (docs/pipeline.md). This
# is what `loss_forms=paper` meant until 2026-12-23 (the archived tables of
# docs/results_archive.md were measured with it).
defaults:
  - paper
  - _self_

train:
  l2_scaling: increments
