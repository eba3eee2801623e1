"""Track identities: the one place their strings are built and parsed.

A track is named by the source that identifies the aircraft: `icao:XXXXXX` (ADS-B, the
24-bit address in hex), `sys:N` (a cooperative vehicle's MAVLink system id), `fleet:NAME`
(an MQTT fleet sender), `rid:ID` (Remote ID: the transmitter's `id_or_mac`), `utm:ID` (a
UTM participant's `uas_id`); IDs as printable text as they are, anything else in hex.
One aircraft heard under several identities is one track, named by the identity whose
track the others joined (companion.core.association). When one identity carries several
aircraft (a duplicated ICAO address), the estimator splits it into `ID~2`, `ID~3`, …;
`base` gives the identity back.
"""

from __future__ import annotations

from typing import Literal

Kind = Literal["icao", "sys", "fleet", "rid", "utm"]
_SPLIT = "~"


def adsb(icao: int) -> str:
    return f"icao:{icao:06X}"


def cooperative(sysid: int) -> str:
    return f"sys:{sysid}"


def fleet(sender: str) -> str:
    return f"fleet:{sender}"


def remote_id(id_or_mac: bytes) -> str:
    """The track of a Remote ID transmitter; `id_or_mac` without its NUL padding."""
    return f"rid:{text_id(id_or_mac)}"


def utm(uas_id: bytes) -> str:
    """The track of a UTM participant (UTM_GLOBAL_POSITION's `uas_id`, NUL padding cut)."""
    return f"utm:{text_id(uas_id)}"


def text_id(raw_id: bytes) -> str:
    """An identity's bytes as a name: printable text as it is, anything else in hex."""
    raw = raw_id.rstrip(b"\0")
    text = raw.decode("ascii", "replace")
    readable = text.isprintable() and text.isascii() and _SPLIT not in text and " " not in text
    return text if readable else raw.hex().upper()


def split(ident: str, k: int) -> str:
    """The k-th (k ≥ 2) aircraft heard under one identity."""
    return f"{ident}{_SPLIT}{k}"


def is_split(ident: str) -> bool:
    return _SPLIT in ident


def base(ident: str) -> str:
    """The identity a (possibly split) track was heard under."""
    return ident.split(_SPLIT, 1)[0]


def parse(ident: str) -> tuple[str, str]:
    """(kind, name) of a track id, split suffix dropped: ("icao", "C0FFEE"), ("sys", "7")."""
    kind, _, name = base(ident).partition(":")
    return kind, name
