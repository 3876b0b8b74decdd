# Adam, lr 1e-3, 200 epochs (paper). Deterministic on CPU for a given seed.
_target_: pimpcs.learn.train.TrainSettings
epochs: 200
batch_size: 1024  # not given by the paper; 256 lands as well but takes ~4x longer
lr: 1.0e-3
dtype: float32    # the exported TorchScript controller is float32
threads: 2        # torch threads; the ablation sets 1 per parallel worker
# L2 residual units. "increments": each state component divided by the std of its one-step
# increment over D. In "physical" units, w2 = 1000 makes L2 dominated by the tilt rate (L/J is
# large) and the sigmoid MLP then barely learns the common thrust mode (No. 7: 19% success at
# 200 epochs); with increments it lands 100% (docs/pipeline.md).
l2_scaling: increments
# Early stopping on a held-out fraction of D's trajectories (never the evaluation's val/test
# episodes) and a learning-rate schedule; off by default (the paper: 200 epochs, constant lr).
val_fraction: 0.0
patience: null        # epochs without a better held-out loss before stopping (needs val_fraction)
lr_schedule: constant # constant | cosine | plateau
min_lr_factor: 0.01   # cosine / plateau floor: lr * min_lr_factor
# The training step: compiled (forward, losses and backward of all members in one C call built
# by the system compiler; 3-4x faster on one core) or torch (autograd). Without a compiler the
# compiled step falls back to torch (logged).
kernel: compiled
# per-term diagnostics (value, active rows, gradient norm and share; pimpcs.learn.diagnostics)
# every this many epochs and at the last, on a fixed batch of diagnostics_rows rows; 0: off
diagnostics_every: 5
diagnostics_rows: 2048
