# @package scenario.nominal
# The paper's task: at rest anywhere in the initial box of D (the system's start box),
# nominal plant.
seed: 100
