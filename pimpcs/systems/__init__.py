"""Plants: the :class:`~pimpcs.systems.base.System` interface and its implementations.

A system is chosen by ``dynamics=<name>``: ``conf/dynamics/<name>.yaml`` names its class in
``_target_`` (any importable ``System`` subclass, in this package or the user's own).
"""

from pimpcs.systems.base import System

__all__ = ["System"]
