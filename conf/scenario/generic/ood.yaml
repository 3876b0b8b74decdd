# @package scenario.ood
# Any system: starts in the system's OOD box, outside the hull of D.
outside_hull: true
seed: 301
