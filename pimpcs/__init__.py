"""pimpcs: physics-informed neural surrogates of MPC, after PI-MPCS (Rivera et al.)."""

__version__ = "0.1.0"
