"""Domain errors. Lower layers raise these; the CLI turns them into one line and exit code 2, the
service into an HTTP status chosen by the error's kind (service.errors_http). Each message names
the field or input at fault.

The kinds: :class:`TrajcastError` itself is bad input (HTTP 422); :class:`NotFoundError` (404),
:class:`StateError` (409), :class:`TooLargeError` (413), :class:`UnavailableError` (503 with
Retry-After), :class:`StorageError` (500), :class:`AuthError` (401) and :class:`ForbiddenError` (403)
say otherwise. A specific error subclasses its package's error and, where it is not bad input, a kind:
``UnknownVehicleError(BridgeError, NotFoundError)``. Among several kinds the first in method
resolution order wins."""

from __future__ import annotations

from typing import Self


class TrajcastError(Exception):
    """Base class of every domain error; as a kind: the input is invalid (HTTP 422).

    ``field`` is the request field at fault, when the layer that knows it adds it (:meth:`in_field`);
    the message then starts with it (``base: no model for vehicle type 'x'``)."""

    field: str | None = None

    def __init__(self, *args: object, field: str | None = None) -> None:
        super().__init__(*args)
        if field is not None:
            self.field = field

    def in_field(self, field: str) -> Self:
        """This error with ``field`` as the field at fault, for a caller to re-raise."""
        self.field = field
        return self

    def __str__(self) -> str:
        text = super().__str__()
        return f"{self.field}: {text}" if self.field else text


# ---------------------------------------------------------------------------------------- kinds


class NotFoundError(TrajcastError):
    """What the request names does not exist: a vehicle, a model, a flight (HTTP 404)."""


class StateError(TrajcastError):
    """The request is valid but the current state does not allow it (HTTP 409)."""


class TooLargeError(TrajcastError):
    """The request asks for more than the service's limits allow (HTTP 413)."""


class UnavailableError(TrajcastError):
    """The service is busy, overloaded or timed out; the same request may succeed later (HTTP 503,
    ``Retry-After: retry_after_s``)."""

    retry_after_s: int = 1


class StorageError(TrajcastError):
    """A file or database of the service cannot be read or written (HTTP 500, with the message)."""


class AuthError(TrajcastError):
    """Credentials are missing or invalid (HTTP 401): no token or key, or a token that is malformed,
    badly signed, expired, for another audience or issuer. ``reason`` is a machine-readable code."""

    def __init__(self, message: str, *, reason: str | None = None, field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.reason = reason


class ForbiddenError(TrajcastError):
    """The caller is authenticated but lacks the scope an operation needs (HTTP 403)."""

    def __init__(self, message: str, *, scope: str | None = None, field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.scope = scope


# ---------------------------------------------------------------------------------------- packages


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


class RegistryStorageError(RegistryError, StorageError):
    """The registry's directories or its active versions cannot be read or written."""


class ModelError(TrajcastError):
    """A model configuration or training/prediction request is invalid."""


class CalibrationError(ModelError):
    """Flights that cannot identify a vehicle's dynamics, or a fit that identified nothing."""


class FleetError(TrajcastError):
    """A fleet scenario, vehicle declaration or network target is invalid."""


class BridgeError(TrajcastError):
    """A MAVLink listener address or bridge setting is invalid, or a vehicle is unknown."""


class UnknownVehicleError(BridgeError, NotFoundError):
    """The bridge tracks no vehicle of that id."""


class VehicleDataError(BridgeError, StateError):
    """A tracked vehicle's data cannot be used yet: no position, or data that cannot be read."""


class RecorderError(TrajcastError):
    """The flight database cannot be opened or written, or a recorded flight is unknown."""


class FlightDatabaseError(RecorderError, StorageError):
    """The flight database is missing, is not one, or cannot be opened or read."""


class ConflictError(TrajcastError):
    """Conflict detection or alerting input is invalid: array shapes, non-finite values, separation minima, thresholds."""
