# The surrogate alone.
_target_: pimpcs.evaluation.safety.SafetySettings
kind: none
