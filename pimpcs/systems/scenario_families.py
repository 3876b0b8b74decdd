"""The scenario families of the systems' suites (``conf/scenario/<system>/``): scenarios that
perturb the plant the same way (a constant wind and gusts; a scaled mass or inertia; a weak
rotor or actuator), so that a claim about held-out perturbations holds out whole families
(:mod:`pimpcs.analysis.distribution`)."""

from __future__ import annotations

# family -> its scenarios (both systems' suites)
FAMILIES: dict[str, tuple[str, ...]] = {
    "nominal": ("nominal",),
    "ood": ("ood",),
    "wind": ("wind", "gust", "strong_wind"),
    "mass": ("mismatch", "heavy_20", "heavy_30", "light_20", "light_30"),
    "rotor": ("rotor_fault", "rotor_loss", "actuator_fault"),
    "noise": ("noise",),
    "lag": ("lag",),
    "delay": ("delay",),
    "low_fast": ("low_fast",),
}
