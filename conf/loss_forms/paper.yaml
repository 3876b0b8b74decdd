# @package _global_
# The paper's printed forms: Euler successor (eq. 4), L2 against D's successors, L3 without
# margin (scale set by trace(P)), L4 on g(s^+). L4 on a position constraint then has exactly
# zero gradient (its Euler successor does not depend on the control).
loss_forms:
  _target_: pimpcs.learn.losses.LossForms
  successor: euler
  l2: paper
  l3: paper
  l3_margin: 0.0
  l4: paper
lyapunov:
  decrease: 0.0        # the paper's criterion V(s+) <= V(s)
