# Nonlinear MPC expert (CasADi multiple shooting, one RK4 step per period, ZOH).
_target_: pimpcs.expert.MPCSettings
horizon: 20
q: [1.0, 1.0, 10.0, 5.0, 5.0, 0.5]   # stage weights on s
r: [5.0, 5.0]                        # stage weights on u_c
terminal_lqr: true                   # terminal cost = LQR cost-to-go
y_nonneg: true                       # predicted y >= y_margin
y_margin: 0.05                       # m, constraint tightening (README: why)
solver: sqpmethod                    # sqpmethod (qrqp) | fatrop | ipopt
fallback: ipopt                      # retried on a failed solve; null disables
max_iter: 50
