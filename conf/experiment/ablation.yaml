# @package _global_
# The paper's Table I: 8 controllers x 10 seeds, 2 parallel workers, one MLflow parent run.
#   python -m pimpcs +experiment=ablation -m [seed=0,1] [hydra.launcher.n_jobs=4]
defaults:
  - override /hydra/launcher: joblib

hydra:
  sweeper:
    params:
      controller: no1,no2,no3,no4,no5,no6,no7,no8
      seed: 0,1,2,3,4,5,6,7,8,9
  launcher:
    n_jobs: 2
    inner_max_num_threads: 1
    verbose: 10     # joblib prints each finished job: progress on the 40 runs
  callbacks:
    mlflow_sweep:
      _target_: pimpcs.experiments.sweep.MLflowSweepCallback
  sweep:
    dir: multirun/ablation/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${hydra.runtime.choices.controller}-seed${seed}

train:
  threads: 1        # one torch thread per parallel worker (2 workers on 2 cores)

tracking:
  experiment: ablation

eval:
  timing_runs: 1
  runtime_latency: false   # the same network architecture in every run: measured once elsewhere
