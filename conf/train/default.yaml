# Adam, lr 1e-3, 200 epochs (paper). Deterministic on CPU for a given seed.
_target_: pimpcs.train.TrainSettings
epochs: 200
batch_size: 256
lr: 1.0e-3
dtype: float64
threads: 2
