"""The service's geodetic reference as the API edge uses it, and the service clock in UTC.

Inside, everything is in the shared local ENU frame (metres, z up) on the service clock
(``time.monotonic`` seconds). At the edge a request may speak WGS-84 instead (``frame=wgs84``): the
conversions go through :class:`sim.frames.GeoReference`, which owns the geodesy (pymap3d, exact
ellipsoid) and the altitude references. This module only finds that reference and maps the clock.

The reference is the bridge's shared frame (its configured ``reference`` or the first vehicle's
home) or, with no bridge, the configured ``reference``. Without either there is no geodetic frame:
:class:`NoReferenceError` (409) says so and how to set one.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING

from sim.frames import AltitudeReference, GeoReference, GeoReferenceError
from trajcast.errors import StateError, TrajcastError

if TYPE_CHECKING:
    from service.state import Services


class Frame(enum.StrEnum):
    """How a request or response gives positions."""

    ENU = "enu"  # the service's local ENU frame: metres east, north, up of its reference
    WGS84 = "wgs84"  # latitude and longitude (degrees, WGS-84), altitude per its alt_reference


class NoReferenceError(StateError):
    """The service has no geodetic reference yet (409)."""


class AltitudeReferenceError(TrajcastError):
    """An altitude the service cannot convert to the one asked for (422, naming the field)."""


def service_reference(services: Services) -> GeoReference:
    """The service's geodetic reference; NoReferenceError while it has none."""
    if services.bridge is not None:
        frame = services.bridge.frame
        if frame is not None:
            return frame
    ref = services.settings.reference
    if ref is not None:
        return GeoReference(*ref, services.settings.geoid_undulation_m)
    raise NoReferenceError(
        "the service has no geodetic reference yet: set its reference (TRAJCAST_REFERENCE=lat_deg,lon_deg,alt_m AMSL), or wait for a vehicle's HOME_POSITION"
    )


def check_altitude_reference(ref: GeoReference, reference: AltitudeReference, field: str) -> None:
    """AltitudeReferenceError naming ``field`` when ``ref`` cannot give or take altitudes of ``reference``
    (ellipsoid heights before the geoid undulation is known)."""
    try:
        ref.convert_altitude(0.0, AltitudeReference.AMSL, reference)
    except GeoReferenceError as err:
        raise AltitudeReferenceError(str(err), field=field) from err


class UtcClock:
    """The service clock (monotonic seconds) <-> UTC, through one offset taken now: the two clocks
    drift apart by the host's NTP slew (under a second a day), so it is taken anew each time one is made."""

    def __init__(self, monotonic: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time) -> None:
        self.offset_s = wall() - monotonic()  # UTC epoch seconds - service seconds

    def utc(self, t_s: float) -> datetime:
        return datetime.fromtimestamp(t_s + self.offset_s, tz=UTC)

    def service_s(self, when: datetime) -> float:
        if when.tzinfo is None:
            raise TrajcastError(f"{when.isoformat()}: a time without a time zone; give UTC (Z)")
        return when.timestamp() - self.offset_s
