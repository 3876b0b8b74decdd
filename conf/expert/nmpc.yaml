# Nonlinear MPC expert of any system (CasADi multiple shooting, one RK4 step per period, ZOH).
_target_: pimpcs.expert.MPCSettings
horizon: 20
q: null                              # stage weights on s (null: the system's default_q)
r: null                              # stage weights on u_c (null: the system's default_r)
terminal_lqr: true                   # terminal cost = LQR cost-to-go
state_constraints: true              # predicted states in the system's constraint box
constraint_margin: 0.05              # tightening of every state bound (docs/pipeline.md: why)
solver: sqpmethod                    # sqpmethod (qrqp) | fatrop | ipopt
fallback: ipopt                      # retried on a failed solve; null disables
max_iter: 50
# how the main solver runs: generated (CasADi-generated C, built once per system and settings
# into the cache, ~2.5x faster per solve) | interpreted (CasADi's virtual machine) | auto
# (generated where a C compiler is present). The same solutions: not part of any cache key.
backend: auto
# Offset-free MPC (expert=offset_free sets it; docs/experts.md): a constant disturbance on the
# velocity states, estimated by an observer, and the cost's steady-state target from it
disturbance_model: false
observer_gain: 0.2                   # low-pass gain of the disturbance observer
delay: 0                             # periods between measurement and action the MPC predicts across
