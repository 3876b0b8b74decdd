# Runtime safety filter (pimpcs/safety.py): each step the surrogate's action is checked with the
# nominal model; where the check fails the MPC acts for that step.
_target_: pimpcs.safety.SafetySettings
kind: filter
horizon: 10          # periods (0.5 s) forward-simulated under the surrogate: y >= y_min at each
y_min: 0.0
margin: 0.0          # V(s+) <= (1 - margin) V(s) outside the goal set V <= goal_v
goal_v: null         # null: the largest V of a drone at rest on the landing pad
thrust_tol: 0.02     # fraction of the thrust range a command may pass a limit by
timing_episodes: 3   # single-episode runs per scenario for the per-step latency
substeps: 1          # RK4 steps per period in the predictions: 1 = the MPC's own model
