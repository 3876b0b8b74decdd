# The surrogate alone.
_target_: pimpcs.safety.SafetySettings
kind: none
