# Hydra's basic sweeper whose runs that differ only in controller and seed are trained as stacked
# ensembles, one job per ensemble (pimpcs/plugins/ensemble_sweeper.py); +experiment=ablation.
_target_: pimpcs.plugins.ensemble_sweeper.EnsembleSweeper  # Hydra finds plugins by module.class
max_batch_size: null
params: null
ensemble: true           # false: one job per run (Hydra's basic sweeper)
# an ensemble job's hydra.sweep.subdir (its controller and seed are its members'); null: the
# sweep's own. Escaped: resolved in the job, where hydra.job.num is set
ensemble_subdir: \${hydra.job.num}-ensemble
