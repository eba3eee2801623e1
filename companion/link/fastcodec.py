"""Our own decoder for the MAVLink 2 messages every tick receives (no I/O; issue 34).

pymavlink's parser costs 16-43 µs a datagram in pure Python; most of it is general
machinery (a byte-at-a-time state machine, a CRC object, signing and statistics). A
datagram made only of unsigned MAVLink 2 frames of the messages in `HOT` is decoded here
instead: header, X.25 CRC with the message's CRC_EXTRA (in C, `binascii`), the payload's zero
truncation undone, fields unpacked and ordered as pymavlink orders them. The field layouts
are read from pymavlink's dialect at import, so both agree on the wire by construction,
and `tests/test_fastcodec.py` checks every field against pymavlink's decode. Anything else
(a signed frame, MAVLink 1, another message, a bad CRC, bytes between frames, a truncated
tail) returns None: pymavlink decides it, with its reasons, exactly as before.
"""

from __future__ import annotations

import binascii
import operator
import struct
from typing import Any

from pymavlink.dialects.v20 import common as M

_STX_V2 = 0xFD
_HEADER = 10  # STX, len, incompat, compat, seq, sysid, compid, msgid (3)
HOT = (
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_SYS_STATUS,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
    M.MAVLINK_MSG_ID_ATTITUDE,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_MISSION_CURRENT,
    M.MAVLINK_MSG_ID_ALTITUDE,
    M.MAVLINK_MSG_ID_COMMAND_ACK,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_ADSB_VEHICLE,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    M.MAVLINK_MSG_ID_COLLISION,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,  # filter mode's upstream, the simulator
)


_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))  # each byte's bits reversed


def crc_x25(data: bytes | bytearray, extra: int | None = None) -> int:
    """MAVLink's CRC-16/MCRF4XX of `data`, then of the CRC_EXTRA byte if given. It is the
    bit-reflected CRC-CCITT, so `binascii.crc_hqx` (C) computes it on the bytes reflected:
    crc(D) = rev16(crc_hqx(rev8(D), 0xFFFF))."""
    buf = bytes(data) if extra is None else bytes(data) + bytes((extra,))
    c = binascii.crc_hqx(buf.translate(_REV8), 0xFFFF)
    return _REV8[c & 0xFF] << 8 | _REV8[c >> 8]


class FastMessage:
    """A decoded message with pymavlink's interface where the companion reads it: its
    fields as attributes, `get_type`, `get_srcSystem`, `get_srcComponent`, `get_msgbuf`."""

    def __init__(self, name: str, src: int, comp: int, buf: bytes) -> None:
        self._type, self._src, self._comp, self._buf = name, src, comp, buf

    def get_type(self) -> str:
        return self._type

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._src

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self._comp

    def get_msgbuf(self) -> bytes:
        return self._buf


class _Layout:
    """One message's wire layout, from pymavlink's class for it."""

    def __init__(self, cls: Any) -> None:
        assert sum(cls.lengths) == len(cls.lengths), cls  # no arrays but char strings
        self.name: str = cls.msgname
        self.crc_extra: int = cls.crc_extra
        self.unpacker: struct.Struct = cls.unpacker
        self.size: int = cls.unpacker.size
        self.names: tuple[str, ...] = tuple(cls.fieldnames)
        self.ordered = operator.itemgetter(*cls.orders)  # wire order → pymavlink's order
        self.wire_names: tuple[str, ...] = tuple(cls.ordered_fieldnames)
        # pymavlink's order → wire order
        self.wire = operator.itemgetter(*(self.names.index(n) for n in self.wire_names))
        self.chars: tuple[str, ...] = tuple(
            name for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True) if t == "char"
        )


_LAYOUTS = {i: _Layout(M.mavlink_map[i]) for i in HOT}
SETPOINT = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED


def _frame(msg_id: int, lay: _Layout, wire_values: Any, sysid: int, compid: int, seq: int) -> bytes:
    payload = lay.unpacker.pack(*wire_values).rstrip(b"\0") or b"\0"
    head = struct.pack(
        "<BBBBBBBHB", _STX_V2, len(payload), 0, 0, seq, sysid, compid, msg_id & 0xFFFF,
        msg_id >> 16,
    )  # fmt: skip
    return head + payload + struct.pack("<H", crc_x25(head[1:] + payload, lay.crc_extra))


def encode(msg_id: int, values: tuple[Any, ...], sysid: int, compid: int, seq: int) -> bytes:
    """Hot message `msg_id` (fields in pymavlink's order, as its `_encode` takes them; no
    char fields) as an unsigned MAVLink 2 frame, trailing payload zeros dropped as MAVLink 2
    asks: the bytes pymavlink packs (`tests/test_fastcodec.py`)."""
    lay = _LAYOUTS[msg_id]
    return _frame(msg_id, lay, lay.wire(values), sysid, compid, seq)


def pack(msg: Any, mav: Any) -> bytes:
    """`msg.pack(mav)`'s bytes (pymavlink's message and link objects): here where the link
    is unsigned MAVLink 2 and the message a hot one without char fields, else by pymavlink."""
    msg_id = msg.get_msgId()  # not `msg.id`: COLLISION has a field of that name
    lay = _LAYOUTS.get(msg_id)
    if lay is None or lay.chars or mav.signing.sign_outgoing:
        return bytes(msg.pack(mav))
    values = [getattr(msg, name) for name in lay.wire_names]
    return _frame(msg_id, lay, values, mav.srcSystem, mav.srcComponent, mav.seq)


def decode_datagram(data: bytes) -> list[FastMessage] | None:
    """The messages of a datagram of whole, unsigned MAVLink 2 frames of `HOT` messages,
    each with a good CRC; None for any other datagram (pymavlink's to decode)."""
    out: list[FastMessage] = []
    i, n = 0, len(data)
    while i < n:
        if n - i < _HEADER + 2 or data[i] != _STX_V2 or data[i + 2] != 0:
            return None  # not v2, or signed / unknown incompatibility flags
        plen = data[i + 1]
        end = i + _HEADER + plen + 2
        lay = _LAYOUTS.get(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
        if lay is None or end > n:
            return None
        body = data[i + 1 : end - 2]
        if crc_x25(body, lay.crc_extra) != data[end - 2] | data[end - 1] << 8:
            return None
        payload = body[_HEADER - 1 :]
        if plen < lay.size:
            payload += bytes(lay.size - plen)  # MAVLink 2 drops trailing zeros
        values = lay.unpacker.unpack_from(payload)
        msg = FastMessage(lay.name, data[i + 5], data[i + 6], data[i:end])
        fields = msg.__dict__
        fields.update(zip(lay.names, lay.ordered(values), strict=True))
        for name in lay.chars:  # a char string: as pymavlink gives it, text up to a NUL
            raw = fields[name].rstrip(b"\0")
            fields[f"_{name}_raw"] = raw
            fields[name] = raw.split(b"\0", 1)[0].decode("ascii", errors="replace")
        out.append(msg)
        i = end
    return out
