"""Geohash cells: the spatial partition of the MQTT fleet feed.

A geohash of precision p splits the globe into 32^p cells (5p bits, longitude first,
interleaved). A companion publishes its reports into its own cell and subscribes to the
3 x 3 block around it, so any sender closer than the smaller cell side (`cell_size_m`)
is always heard, and traffic beyond about two cells is never delivered.
"""

from __future__ import annotations

import math

_BASE32 = "0123456789bcdefghjkmnpqrstuvwxyz"
_EARTH_M_PER_DEG = 111_320.0


def _bits(precision: int) -> tuple[int, int]:
    """(longitude bits, latitude bits) of a precision."""
    total = 5 * precision
    return (total + 1) // 2, total // 2


def cell_deg(precision: int) -> tuple[float, float]:
    """(latitude, longitude) extent of a cell in degrees."""
    lon_bits, lat_bits = _bits(precision)
    return 180.0 / 2**lat_bits, 360.0 / 2**lon_bits


def cell_size_m(precision: int, lat_deg: float) -> tuple[float, float]:
    """(north-south, east-west) extent of a cell at `lat_deg`, metres."""
    dlat, dlon = cell_deg(precision)
    return dlat * _EARTH_M_PER_DEG, dlon * _EARTH_M_PER_DEG * math.cos(math.radians(lat_deg))


def encode(lat_deg: float, lon_deg: float, precision: int) -> str:
    """The cell holding (lat, lon). Raises ValueError outside [-90, 90] x [-180, 180]."""
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0) or not 1 <= precision <= 12:
        raise ValueError(f"cannot geohash lat {lat_deg!r}, lon {lon_deg!r} at {precision!r}")
    lat_lo, lat_hi, lon_lo, lon_hi = -90.0, 90.0, -180.0, 180.0
    chars: list[str] = []
    bit, value, even = 0, 0, True
    while len(chars) < precision:
        if even:
            mid = (lon_lo + lon_hi) / 2
            if lon_deg >= mid:
                value, lon_lo = value * 2 + 1, mid
            else:
                value, lon_hi = value * 2, mid
        else:
            mid = (lat_lo + lat_hi) / 2
            if lat_deg >= mid:
                value, lat_lo = value * 2 + 1, mid
            else:
                value, lat_hi = value * 2, mid
        even = not even
        bit += 1
        if bit == 5:
            chars.append(_BASE32[value])
            bit, value = 0, 0
    return "".join(chars)


def center(cell: str) -> tuple[float, float]:
    """(lat, lon) of a cell's centre."""
    lat_lo, lat_hi, lon_lo, lon_hi = -90.0, 90.0, -180.0, 180.0
    even = True
    for ch in cell:
        value = _BASE32.index(ch)
        for shift in range(4, -1, -1):
            bit = (value >> shift) & 1
            if even:
                mid = (lon_lo + lon_hi) / 2
                lon_lo, lon_hi = (mid, lon_hi) if bit else (lon_lo, mid)
            else:
                mid = (lat_lo + lat_hi) / 2
                lat_lo, lat_hi = (mid, lat_hi) if bit else (lat_lo, mid)
            even = not even
    return (lat_lo + lat_hi) / 2, (lon_lo + lon_hi) / 2


def block(lat_deg: float, lon_deg: float, precision: int) -> list[str]:
    """The cell of (lat, lon) and its (up to 8) neighbours, sorted, without repeats.

    Neighbours are found from the cell's centre, so a point on a cell edge still gets the
    block of its own cell. Longitude wraps at the antimeridian; at the poles the missing
    row is left out.
    """
    dlat, dlon = cell_deg(precision)
    lat_c, lon_c = center(encode(lat_deg, lon_deg, precision))
    cells = set()
    for i in (-1, 0, 1):
        lat = lat_c + i * dlat
        if not -90.0 <= lat <= 90.0:
            continue
        for j in (-1, 0, 1):
            lon = (lon_c + j * dlon + 180.0) % 360.0 - 180.0
            cells.add(encode(lat, lon, precision))
    return sorted(cells)
