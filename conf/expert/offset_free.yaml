# Offset-free MPC (pimpcs.expert.estimation): the nmpc expert with a constant disturbance (an
# acceleration on each velocity state) in its prediction model, estimated from the measured
# states by an observer, and the cost's steady-state target computed from the estimate, so that
# a constant mismatch (a payload's mass, a steady wind, a weak rotor) leaves no offset.
# expert.delay=N adds the delay predictor (N control periods between measurement and action).
# Runs CasADi's interpreted solver (~1.3 ms per step with the observer and the target).
defaults:
  - nmpc
  - _self_
disturbance_model: true
observer_gain: 0.2   # chosen on the harder suite's validation split (docs/results_studies.md)
delay: 0
