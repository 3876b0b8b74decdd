# @package scenario.nominal
# The paper's task: at rest anywhere in the initial box of D, nominal plant.
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
seed: 100
