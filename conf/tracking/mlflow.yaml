# MLflow tracking. uri null = sqlite:///<launch dir>/mlflow.db (absolute path).
enabled: true
uri: null
experiment: pimpcs
tags: {}
