"""Typed exceptions and the status bit-flags that ride through a simulation.

Inside ``jit`` nothing raises: the step reports problems as bits of ``info.status``
(see :class:`Status`). The host driver (:func:`jaxcoh.simulate.run`) turns them into
the exceptions below, with the offending values in the message.
"""

from __future__ import annotations

import enum


class Status(enum.IntFlag):
    """Bit-flags of ``StepInfo.status``. ``OK`` (0) means nothing went wrong."""

    OK = 0
    NEIGHBOR_OVERFLOW = 1
    """jax-md's neighbour buffer (or cell list) overflowed: pairs were dropped."""
    CUTOFF_TOO_SMALL = 2
    """The neighbour cutoff no longer covers the largest pair plus its reach."""
    NONFINITE = 4
    """A position or velocity became NaN or infinite."""
    OUTSIDE_BOX = 8
    """A particle centre left the box by more than its radius."""
    PAIR_OVERFLOW = 16
    """More pairs could touch within the step than the candidate buffer holds."""
    CONTACT_OVERFLOW = 32
    """More pairs touched than the resting-contact buffer holds."""


class JaxcohError(Exception):
    """Base class of every error jaxcoh raises on purpose."""


class ConfigError(JaxcohError, ValueError):
    """A setting, parameter or initial condition is invalid (names field and value)."""


class NeighborListOverflow(JaxcohError, RuntimeError):
    """The neighbour list could not be grown enough to hold every pair."""


class SimulationError(JaxcohError, RuntimeError):
    """A simulation produced a state that cannot be continued."""

    def __init__(self, message: str, status: int = 0, step: int | None = None):
        super().__init__(message)
        self.status = Status(status)
        self.step = step


def describe_status(status: int) -> str:
    """Human-readable list of the bits set in ``status``."""
    status = Status(int(status))
    if not status:
        return "OK"
    return ", ".join(s.name for s in Status if s and s in status)
