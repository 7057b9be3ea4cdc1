"""Domain errors. Lower layers raise these; the CLI turns them into one line and exit code 2,
the service (later) into HTTP 4xx. Each message names the field or input at fault."""


class TrajcastError(Exception):
    """Base class for every error a user can cause with bad input."""


class ProfileError(TrajcastError):
    """A vehicle profile is unknown, incomplete or has an invalid value."""


class ScenarioError(TrajcastError):
    """A scenario name or its parameters are invalid."""


class DatasetError(TrajcastError):
    """A dataset or flight file cannot be read or written."""


class ConfigError(TrajcastError):
    """A simulation or generation parameter is out of range."""


class FlightLogError(TrajcastError):
    """A flight log (CSV, ULog, tlog) lacks the data needed, or its data are invalid."""


class RegistryError(TrajcastError):
    """A model artifact is unknown, corrupt, tampered with, or cannot be written."""


class ModelError(TrajcastError):
    """A model configuration or training/prediction request is invalid."""


class FleetError(TrajcastError):
    """A fleet scenario, vehicle declaration or network target is invalid."""


class BridgeError(TrajcastError):
    """A MAVLink listener address or bridge setting is invalid, or a vehicle is unknown."""


class RecorderError(TrajcastError):
    """The flight database cannot be opened or written, or a recorded flight is unknown."""


class AuthError(TrajcastError):
    """Credentials are missing or invalid (HTTP 401): no token or key, or a token that is malformed,
    badly signed, expired, for another audience or issuer. ``reason`` is a machine-readable code."""

    def __init__(self, message: str, *, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason


class ForbiddenError(TrajcastError):
    """The caller is authenticated but lacks the scope an operation needs (HTTP 403)."""

    def __init__(self, message: str, *, scope: str | None = None) -> None:
        super().__init__(message)
        self.scope = scope


class ConflictError(TrajcastError):
    """Conflict detection or alerting input is invalid: array shapes, non-finite values, separation minima, thresholds."""
