"""The expert: a nonlinear MPC in CasADi that lands the drone."""

from pimpcs.expert.mpc import NMPC, MPCSettings, SolveStats

__all__ = ["MPCSettings", "NMPC", "SolveStats"]
