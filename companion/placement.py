"""Where and when a report is: the local NED frame, the range gates and the UTC clock (issue 35).

One `Placement` per vehicle, owned by the runtime (`CompanionCore.placement`): the vehicle
link's decoder writes what the autopilot states (its origin, HOME_POSITION's altitude, its
own position, its GNSS time) and places the traffic it hears with it; the fleet feed's
reports are placed with the same object. No I/O: the frame is the autopilot's
(GPS_GLOBAL_ORIGIN, else HOME_POSITION), the clock the host's until the autopilot states UTC.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from companion.config import TrafficConfig
from companion.geodesy import LocalFrame

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class Origin:
    """The local frame's origin as a message stated it (`source`: its message name)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    source: str


class OriginFrame:
    """The autopilot's local NED frame about its origin, and where the origin came from."""

    def __init__(self, origin: Origin) -> None:
        self.origin = origin
        self._frame = LocalFrame(origin.lat_deg, origin.lon_deg, origin.alt_m)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> Arr:
        return np.array(self._frame.to_ned(lat_deg, lon_deg, alt_m))

    def to_geodetic(self, p_ned_m: Arr) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a local NED position."""
        n, e, d = np.asarray(p_ned_m, dtype=float).tolist()
        return self._frame.to_geodetic(n, e, d)


class _Positioned(Protocol):
    """A mission item: (lat_deg, lon_deg, alt_m, altitude relative to home), or None."""

    @property
    def where(self) -> tuple[float, float, float, bool] | None: ...


class Placement:
    """The local frame, home altitude, own position and UTC offset of one vehicle."""

    def __init__(self, traffic: TrafficConfig) -> None:
        self.traffic = traffic
        self.frame: OriginFrame | None = None
        self.home_alt_m: float | None = None  # HOME_POSITION's altitude (mission items)
        self.own_p_ned_m: Arr | None = None  # the range and altitude gates' centre
        # UTC seconds = receive time + this (None: unknown; Remote ID ages then assumed): the
        # host's clock at start (`CompanionCore.set_utc_offset`), then the autopilot's
        # SYSTEM_TIME whenever it states one.
        self.utc_offset_s: float | None = None

    def set_origin(self, origin: Origin) -> None:
        """An origin the autopilot stated: GPS_GLOBAL_ORIGIN is the frame whenever heard;
        HOME_POSITION sets the home altitude, and the frame until a GPS_GLOBAL_ORIGIN."""
        if origin.source == "HOME_POSITION":
            self.home_alt_m = origin.alt_m
        if (
            self.frame is None
            or origin.source == "GPS_GLOBAL_ORIGIN"
            or self.frame.origin.source != "GPS_GLOBAL_ORIGIN"
        ):
            self.frame = OriginFrame(origin)

    def locate(self, lat_deg: float, lon_deg: float, alt_m: float) -> Arr | str:
        """A neighbor's geodetic position in local NED, or why it is not used (no origin,
        out of range, outside the range and altitude gates about own position)."""
        if self.frame is None:
            return "no NED origin yet"
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            return "lat/lon out of range"
        p = self.frame.to_ned(lat_deg, lon_deg, alt_m)
        if self.own_p_ned_m is None:
            return p
        d = p - self.own_p_ned_m
        if float(np.hypot(d[0], d[1])) > self.traffic.max_range_m:
            return "out of range"
        if abs(float(d[2])) > self.traffic.max_alt_diff_m:
            return "out of altitude band"
        return p

    def locate_item(self, item: _Positioned) -> Arr | None:
        """A mission item's position in the local NED frame as it is now (None without a
        position or an origin): relative altitudes above HOME_POSITION's, else the origin's."""
        if item.where is None or self.frame is None:
            return None
        lat, lon, z, relative = item.where
        if relative:
            z += self.frame.origin.alt_m if self.home_alt_m is None else self.home_alt_m
        return self.frame.to_ned(lat, lon, z)
