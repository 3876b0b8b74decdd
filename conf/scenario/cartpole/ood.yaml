# @package scenario.ood
# Out of distribution: wider tilt and initial velocities, only starts outside the hull of D.
outside_hull: true
seed: 201
