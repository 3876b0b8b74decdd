# python -m pimpcs.experts [+experiment=harder] [split=test] [out=FILE]: MPC experts side by
# side on the same episodes of the scenario suite, beside the LQR and the stabilizer alone.
defaults:
  - config
  - _self_

split: test
out: null         # default: experts.json in the launch directory
# name: overrides of the expert config (conf/expert; the default nmpc unless expert=...), and
# optionally `scenarios`, the names it runs on (the delay-aware MPCs predict one period ahead:
# on a plant without that delay they mispredict, diverge and spend seconds per episode in the
# fallback solver)
variants:
  nmpc: {}
  offset_free: {disturbance_model: true, observer_gain: 0.2}
  delay_aware: {delay: 1, scenarios: [delay]}
  offset_free_delay_aware: {disturbance_model: true, observer_gain: 0.2, delay: 1, scenarios: [delay]}
