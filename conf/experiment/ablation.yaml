# @package _global_
# The paper's Table I: 8 controllers x 10 seeds, one MLflow run each under one parent run.
# The sweeper (hydra/sweeper=pimpcs_ensemble) trains the runs that differ only in controller and
# seed as stacked ensembles: 2 jobs, one per core, No. 1-5 x 10 seeds (50 members, no auxiliary
# states) and No. 6-8 x 10 seeds (30 members with the auxiliary set: ~1.6x the cost per member).
# Each run equals the job of its controller and seed (tests/test_ensemble); a narrower sweep
# (seed=0,1 / controller=no1,no7) is merged alike; one run without -m trains just that run.
#   python -m pimpcs +experiment=ablation -m [seed=0,1] [controller=no1,no7]
#   python -m pimpcs +experiment=ablation -m hydra.sweeper.ensemble=false   (one job per run: 80)
defaults:
  - override /hydra/sweeper: pimpcs_ensemble
  - override /hydra/launcher: joblib

hydra:
  sweeper:
    params:
      controller: no1,no2,no3,no4,no5,no6,no7,no8
      seed: 0,1,2,3,4,5,6,7,8,9
  launcher:
    n_jobs: 2
    inner_max_num_threads: 1
    verbose: 10     # joblib prints each finished job: progress on the jobs
  callbacks:
    mlflow_sweep:
      _target_: pimpcs.runs.sweep.MLflowSweepCallback
  sweep:
    dir: multirun/ablation/${now:%Y-%m-%d_%H-%M-%S}
    # a job of one run; an ensemble job's is <num>-ensemble (hydra.sweeper.ensemble_subdir)
    subdir: ${hydra.job.num}-${hydra.runtime.choices.controller}-seed${seed}

train:
  threads: 1        # one torch thread per parallel worker (2 workers on 2 cores)

tracking:
  experiment: ablation

eval:
  timing_runs: 1
  runtime_latency: false   # the same network architecture in every run: measured once elsewhere
