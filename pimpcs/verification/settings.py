"""``verify``: the run's proof stage (a region of attraction of the exported controller's
closed loop, :func:`pimpcs.verification.verify_controller_dir`), off by default."""

from __future__ import annotations

from dataclasses import dataclass

from pimpcs.util.schema import setting, validate


@dataclass(frozen=True)
class VerifySettings:
    """What the main run's ``verify`` stage proves and how long it may search."""

    # prove a region of attraction after training (off: a proof of the default controller takes
    # minutes, more than a fifth of the default run; benchmarks/bench_verify.py measures it)
    enabled: bool = False
    # which Lyapunov profile: the run's P, one fitted to the learned closed loop, or both
    P: str = setting("both", choices=("run", "fit", "both"))
    alpha: float = setting(1e-3, ge=0, lt=1)  # the decrease proved: V(F(s)) <= (1 - alpha) V(s)
    time_limit: float = setting(300.0, gt=0)  # seconds for all proofs of the run
    max_boxes: int = setting(2_000_000, ge=1)  # boxes per shell of levels
    # cover the network's float32 evaluation (torch's) by a rounding bound on its output
    float32: bool = True

    def __post_init__(self) -> None:
        validate(self, "verify")
