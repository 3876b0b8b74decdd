# @package scenario.nominal
# Tilted starts at rest on most of the track (the system's start box), nominal plant.
seed: 200
