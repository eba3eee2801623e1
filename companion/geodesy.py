"""WGS-84 geodetic ⇄ local NED about an origin, in closed form (the one implementation).

The companion converts every traffic report and the simulator every message it encodes, so
this runs thousands of times a simulated second: plain floats, the origin's trigonometry
computed once. Geodetic → ECEF is the textbook closed form; ECEF → geodetic is Heikkinen's
exact closed form (Zhu 1993 gives the same), accurate to well below a millimetre from the
surface to orbit. `tests/test_geodesy.py` checks both against pymap3d.
"""

from __future__ import annotations

import math

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_B_M = WGS84_A_M * (1.0 - WGS84_F)
_EP2 = (WGS84_A_M**2 - _B_M**2) / _B_M**2  # second eccentricity squared


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """ECEF (x, y, z) in metres of a geodetic point (height above the ellipsoid)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s_lat, c_lat = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - _E2 * s_lat * s_lat)
    r = (n + alt_m) * c_lat
    return r * math.cos(lon), r * math.sin(lon), (n * (1.0 - _E2) + alt_m) * s_lat


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of an ECEF point (Heikkinen 1982, exact; not at the centre)."""
    a2, b2 = WGS84_A_M * WGS84_A_M, _B_M * _B_M
    p2 = x * x + y * y
    p = math.sqrt(p2)
    z2 = z * z
    f = 54.0 * b2 * z2
    g = p2 + (1.0 - _E2) * z2 - _E2 * (a2 - b2)
    c = _E2 * _E2 * f * p2 / (g * g * g)
    s = (1.0 + c + math.sqrt(c * c + 2.0 * c)) ** (1.0 / 3.0)
    k = s + 1.0 + 1.0 / s
    pp = f / (3.0 * k * k * g * g)
    q = math.sqrt(1.0 + 2.0 * _E2 * _E2 * pp)
    r0_sq = 0.5 * a2 * (1.0 + 1.0 / q) - pp * (1.0 - _E2) * z2 / (q * (1.0 + q)) - 0.5 * pp * p2
    r0 = -(pp * _E2 * p) / (1.0 + q) + math.sqrt(max(r0_sq, 0.0))
    t = p - _E2 * r0
    u = math.sqrt(t * t + z2)
    v = math.sqrt(t * t + (1.0 - _E2) * z2)
    z0 = b2 * z / (WGS84_A_M * v)
    alt = u * (1.0 - b2 / (WGS84_A_M * v))
    lat = math.atan2(z + _EP2 * z0, p)
    return math.degrees(lat), math.degrees(math.atan2(y, x)), alt


class LocalFrame:
    """Local NED (north, east, down; metres) about a geodetic origin (lat, lon, alt)."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float) -> None:
        self.lat0_deg, self.lon0_deg, self.alt0_m = lat0_deg, lon0_deg, alt0_m
        lat, lon = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sl, self._cl = math.sin(lat), math.cos(lat)
        self._so, self._co = math.sin(lon), math.cos(lon)
        self._x0, self._y0, self._z0 = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(n, e, d) in metres of a geodetic point."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        t = co * dx + so * dy
        east = -so * dx + co * dy
        north = -sl * t + cl * dz
        up = cl * t + sl * dz
        return north, east, -up

    def to_geodetic(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a local NED point."""
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        up = -d_m
        t = -sl * n_m + cl * up
        dz = cl * n_m + sl * up
        dx = co * t - so * e_m
        dy = so * t + co * e_m
        return ecef_to_geodetic(self._x0 + dx, self._y0 + dy, self._z0 + dz)
