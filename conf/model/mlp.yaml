# The paper's surrogate: 6-10-10-10-2 MLP (k = 4 linear layers), sigmoid, 312 parameters.
_target_: pimpcs.learn.model.ModelSettings
hidden: 10
depth: 3            # hidden layers; linear layers = depth + 1
activation: sigmoid # a key of pimpcs.learn.model.ACTIVATIONS
normalize: true     # standardise inputs and outputs with the statistics of D (inside the model)
