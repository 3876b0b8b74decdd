# pimpcs's Optuna ask-and-tell sweeper (pimpcs/plugins/tuning/); the studies live in sweeps/sweep/.
_target_: pimpcs.plugins.tuning.sweeper.OptunaSweeper  # Hydra finds plugins by module.class
study_name: pimpcs
storage: null            # null = sqlite:///<launch dir>/optuna.db (separate from MLflow's store)
n_trials: 30
n_parallel: 2            # trials launched at once (each one job, or len(seeds) with ensemble=false)
seeds: [0, 1, 2]
objectives: [val/success_rate, val/safe_rate]   # validation split, mean over the scenarios
directions: [maximize, maximize]
weighted: null           # e.g. {val/success_rate: 1.0, val/safe_rate: 1.0}: one weighted objective
sampler_seed: 0          # drivers started together on one study: a different seed each
ensemble: true           # one job per trial, its seeds as one stacked ensemble; false: one per seed
refill: true             # start a trial as soon as one ends (false: n_parallel at a time)
search_space: {}
