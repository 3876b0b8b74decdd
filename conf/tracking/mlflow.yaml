# MLflow tracking. uri null = sqlite:///<launch dir>/mlflow.db (absolute path).
enabled: true
uri: null
experiment: pimpcs
parent_run_id: null   # nest this run under another (set by the sweeps)
register_model: null  # a name: each run's controller also becomes a version of that registered model
tags: {}
