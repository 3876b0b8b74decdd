# No auxiliary states.
_target_: pimpcs.learn.auxiliary.AuxSettings
kind: none
n_in: 0
n_origin: 0
