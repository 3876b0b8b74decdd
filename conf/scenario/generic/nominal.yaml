# @package scenario.nominal
# Any system: starts in the system's start box, nominal plant.
seed: 300
