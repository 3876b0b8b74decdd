# The paper's D: 21 x 13 grid, x in [-2.5, 2.5], y in [3.5, 6.5], spacing 0.25 -> 273 starts.
_target_: pimpcs.data.InitialStateSet
kind: grid
low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
spacing: 0.25
