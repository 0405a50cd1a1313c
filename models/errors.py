"""User-facing errors of ``models``, and their base. Each message says what is wrong and, where it
can, how to fix it.

The CLI prints any ``EdgerouteError`` as one line and exits non-zero; the service maps them to
problem+json responses (``service.errors.EDGEROUTE_ERROR_STATUS``). Anything else is a bug and keeps
its traceback. ``simulator_bridge.errors`` and ``service.errors`` hold the other packages' errors.
"""


class EdgerouteError(Exception):
    """Base of every error caused by the user's input rather than by a bug."""


class NetworkError(EdgerouteError, ValueError):
    """The net file is missing, corrupt, or has no drivable roads."""


class UnknownJunctionError(EdgerouteError, KeyError):
    """A junction id that the network does not have."""

    def __init__(self, junction_id: str) -> None:
        super().__init__(junction_id)
        self.junction_id = junction_id

    def __str__(self) -> str:
        return f"unknown junction {self.junction_id!r}: it is not in this network"


class UnreachableError(EdgerouteError):
    """No drivable path joins source to destination."""


class SnapshotFormatError(EdgerouteError, ValueError):
    """Bytes that are not a valid snapshot."""


class ScenarioError(EdgerouteError):
    """A scenario folder or build option that cannot be used."""


class RedisUnavailableError(EdgerouteError, ConnectionError):
    """Redis cannot be reached, or stopped answering within the client's timeouts."""


class RouteQueryError(EdgerouteError, ValueError):
    """A route query that cannot be answered as asked: a junction index out of range, the same
    junction as source and destination, a bad K, or a given route whose edges do not join up."""


class SnapshotMismatchError(EdgerouteError, ValueError):
    """A snapshot taken on a different road network than the one it is used with."""


class TrajectoryError(EdgerouteError, ValueError):
    """A driving-history file that cannot be used: unreadable, wrong columns, or no usable rows."""


class NoActiveModelError(EdgerouteError):
    """No model bundle is active that could answer the request: activate a generic bundle
    (POST /v1/models/{id}/activate) or ship one under the bundles directory."""


class BundleError(EdgerouteError, ValueError):
    """A bundle that cannot be used; the message names the failed check."""


class PreferenceError(EdgerouteError, ValueError):
    """A preference vector with an unknown attribute, value, or priority."""
