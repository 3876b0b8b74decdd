"""pimpcs's Hydra plugins (the ``hydra.plugins`` entry points of ``pyproject.toml``).

- :mod:`.ensemble_sweeper`: ``hydra/sweeper=pimpcs_ensemble``, a sweep's runs that differ only in
  controller and seed trained as stacked ensembles;
- :mod:`.tuning`: ``hydra/sweeper=pimpcs_optuna``, the Optuna study (``+sweep=tune``);
- :mod:`.ray_launcher`: ``hydra/launcher=pimpcs_ray``, jobs as Ray tasks on a cluster;
- :mod:`.search_path`: the sweep definitions, ``sweeps/``, on pimpcs's config search path.
"""
