# @package _global_
# Forms of L2-L4 whose gradient reaches the control (docs: "What the physics-informed losses
# do"); the default. loss_forms=paper restores the paper's printed forms.
loss_forms:
  _target_: pimpcs.learn.losses.LossForms
  successor: rk4       # s^+ = one RK4 step of the nominal model (paper: euler, eq. 4)
  l2: matched          # ||s^+(h(s)) - s^+(u_c)||^2: no floor at perfect imitation
  l3: ratio            # max(V(s^+)/(V(s) + eps tr P) - (1 - margin), 0)^2: P's scale drops out
  l3_margin: ${lyapunov.decrease}   # the decrease the fit of P required
  l3_eps: 1.0e-4
  l4: cbf              # max((1 - gamma) b(s) - b(s^+), 0)^2, b = -g(s + tau f(s, u))
  cbf_tau: 0.5
  cbf_gamma: 0.025     # binds on ~3% of D (each descent's first steps); docs/results_studies.md
lyapunov:
  decrease: 0.05       # V(s+) <= 0.95 V(s) in the fit of P and as L3's margin
