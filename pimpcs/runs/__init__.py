"""A run and its kin: the stages of one run, the run tracked in MLflow, a sweep's parent run.

- :mod:`.pipeline`: one run as stages (D, ``P``, training, evaluation), cached where expensive;
- :mod:`.tracked`: the run inside an MLflow run, an ensemble job's member runs, the untracked run;
- :mod:`.sweep`: a sweep's parent MLflow run (the Hydra callback) and its summary.
"""
