# Runtime safety filter (pimpcs/evaluation/safety.py): each step the surrogate's action is
# checked with the nominal model; where the check fails the MPC acts for that step.
_target_: pimpcs.evaluation.safety.SafetySettings
kind: filter
horizon: 10          # periods forward-simulated under the surrogate, inside the constraint box
# Tightening of the state constraints on the predictions; 0.05 (the MPC's own margin) chosen on
# the validation split: the smallest of {0, 0.05, 0.1} with the MPC's safe rate on gust.
state_margin: 0.05
margin: 0.0          # V(s+) <= (1 - margin) V(s) outside the goal set V <= goal_v
goal_v: null         # null: the largest V at the goal box's corners at rest
input_tol: 0.02      # fraction of an input's range a command may pass a limit by
timing_episodes: 3   # single-episode runs per scenario for the per-step latency
substeps: 1          # RK4 steps per period in the predictions: 1 = the MPC's own model
