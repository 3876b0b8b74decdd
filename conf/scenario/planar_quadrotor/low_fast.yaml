# @package scenario.low_fast
# Constraint-critical: low and descending fast, drifting sideways, so that y >= 0 is active.
# Stopping from 5.5 m/s at full thrust takes about 0.5 m; a controller that brakes late crashes.
low: [-1.0, 1.0, -0.1, -3.0, -5.5, -0.5]
high: [1.0, 2.0, 0.1, 3.0, -4.0, 0.5]
seed: 109
