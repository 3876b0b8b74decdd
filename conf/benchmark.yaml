# python -m pimpcs.benchmark controller_dir=DIR [out=FILE] [split=test]: benchmark an exported
# controller folder (controller.pt + system.json) on the scenario suite and the baselines.
defaults:
  - config
  - _self_

controller_dir: ???
out: null       # default: <controller_dir>/benchmark.json
split: test
