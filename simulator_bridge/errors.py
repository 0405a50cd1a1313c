"""User-facing errors of the simulator bridge: its commands print them as one line (see models.errors)."""

from __future__ import annotations

from models.errors import EdgerouteError


class EvaluationError(EdgerouteError, ValueError):
    """The evaluation was asked for something it cannot measure (duplicate bundle ids, no seeds, ...)."""


class TrainConfigError(EdgerouteError, ValueError):
    """A ``TrainConfig`` field out of range (the CLI prints it as one line)."""


class SyntheticDriverError(EdgerouteError, ValueError):
    """Synthetic-driver settings that cannot be simulated (no drivers, no hours, unknown period)."""


class FleetError(EdgerouteError):
    """The service answered a fleet vehicle with something it cannot drive, or not in time."""


class ClosedLoopError(EdgerouteError, ValueError):
    """A closed-loop evaluation that cannot run as asked (bad policy, share, level or service)."""
