"""Proofs of the learned closed loop: a sound region of attraction ``{V <= c}`` of
``s+ = F(s)`` (one control period of the nominal plant under the exported controller), its
certificate and an independent check, falsification, counterexample-guided fine-tuning.

Modules: :mod:`.intervals` (outward-rounded interval arithmetic and its gradients),
:mod:`.enclosure` (the closed loop over numpy / torch / intervals; sound bounds of the decrease),
:mod:`.search` (branch and bound on one shell of levels), :mod:`.region` (the shells up to the
largest provable level; the closed loop's own ``P``), :mod:`.falsify` (counterexamples),
:mod:`.certificate` (the file and its check), :mod:`.loading` (an exported folder),
:mod:`.controller` (both ``P`` on an exported controller), :mod:`.cegis` (training with
counterexamples). See docs/verification.md.
"""

from pimpcs.verification.controller import fraction_inside, fraction_proved, verify_controller_dir

__all__ = ["fraction_inside", "fraction_proved", "verify_controller_dir"]
