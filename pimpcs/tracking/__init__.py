"""MLflow tracking: the store and a run's lifecycle, what a run records, the controller as a model.

- :mod:`.store`: the tracking URI, the check that a file is an MLflow store, experiments, a run
  opened and closed (stale runs of dead processes closed, KILLED on a signal);
- :mod:`.run_record`: what a run records beside its metrics (parameters and launch tags, its
  description, the runs table's default view);
- :mod:`.mlflow_model`: the controller logged as an MLflow model, its data set and episodes;
- :mod:`.races`: the retry of a row two processes insert into the store at once;
- :mod:`.controller_pyfunc`: the model's code, as MLflow loads it.
"""
