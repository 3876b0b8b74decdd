# A grid over the components the start box spans (null: the system's box), e.g. the paper's D:
# x in [-2.5, 2.5], y in [3.5, 6.5], spacing 0.25 -> 21 x 13 = 273 starts.
_target_: pimpcs.expert.data.InitialStateSet
kind: grid
low: null       # null: the system's start box
high: null
spacing: 0.25
