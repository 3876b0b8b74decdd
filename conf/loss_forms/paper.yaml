# @package _global_
# The paper's printed forms, exactly: Euler successor (eq. 4), L2 against D's successors in
# physical units (train.l2_scaling: physical, the paper's ||s+ - s^+||^2), L3 without margin
# (scale set by trace(P)), L4 on g(s^+). L4 on a position constraint then has exactly
# zero gradient (its Euler successor does not depend on the control). The paper's forms with
# L2 in increment units (each component over the std of its one-step increment, this project's
# default scaling, what `loss_forms=paper` meant before 2026-12-23): loss_forms=paper_increments.
loss_forms:
  _target_: pimpcs.learn.losses.LossForms
  successor: euler
  l2: paper
  l3: paper
  l3_margin: 0.0
  l4: paper
train:
  l2_scaling: physical # the paper's units (docs/losses.md, "The paper's forms, exactly")
lyapunov:
  decrease: 0.0        # the paper's criterion V(s+) <= V(s)
