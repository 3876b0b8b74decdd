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
# 200 epochs); with increments it lands 100% (see README).
l2_scaling: increments
