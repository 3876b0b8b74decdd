"""The expert: a nonlinear MPC in CasADi for any system, and the data it produces."""

from pimpcs.expert import codegen
from pimpcs.expert.mpc import NMPC, MPCSettings, SolveStats

__all__ = ["MPCSettings", "NMPC", "SolveStats", "codegen"]
