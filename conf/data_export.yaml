# python -m pimpcs.data export_dir=DIR : generate (or load from cache) D and write it out.
defaults:
  - config
  - _self_

export_dir: ???
