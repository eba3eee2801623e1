"""The hot-path codec (companion.link.fastcodec) against pymavlink, its reference: every
field of every hot message on random values decoded and packed, MAVLink 2's zero
truncation, and anything it does not handle left to pymavlink (signed frames, other
messages, damage)."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from companion.config import LinkConfig
from companion.link.codec import VELOCITY_ONLY_MASK, Encoder
from companion.link.fastcodec import HOT, crc_x25, decode_datagram, pack

_INTS = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
}  # fmt: skip


def _field(kind: str, length: int) -> st.SearchStrategy[Any]:
    if kind in _INTS:
        lo, hi = _INTS[kind]
        return st.sampled_from([0, lo, hi]) | st.integers(lo, hi)  # zeros: truncation
    if kind == "float":
        return st.floats(width=32) | st.just(0.0)
    assert kind == "char"
    return st.binary(max_size=length)


def _message(msg_id: int) -> st.SearchStrategy[Any]:
    cls = M.mavlink_map[msg_id]
    lengths = dict(zip(cls.ordered_fieldnames, cls.lengths, strict=True))
    parts = [
        _field(t, cls.array_lengths[i] or lengths[name])
        for i, (name, t) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    ]
    return st.tuples(*parts).map(lambda v: cls(*v))


_ANY = st.sampled_from(HOT).flatmap(_message)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


def _pymavlink(data: bytes) -> list[Any]:
    mav = M.MAVLink(None)
    mav.robust_parsing = True
    return [m for m in mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def test_the_crc_is_mavlinks() -> None:
    for data in (b"", b"\x00", b"123456789", bytes(range(256))):
        assert crc_x25(data) == M.x25crc(bytearray(data)).crc
        ref = M.x25crc(bytearray(data))
        ref.accumulate(bytearray([50]))
        assert crc_x25(data, 50) == ref.crc


@settings(max_examples=150, deadline=None)
@given(st.lists(_ANY, min_size=1, max_size=4), st.integers(1, 255), st.integers(0, 255))
def test_every_field_of_every_hot_message_decodes_as_pymavlink_does(
    msgs: list[Any], sysid: int, compid: int
) -> None:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    data = b"".join(bytes(m.pack(mav)) for m in msgs)
    fast, ref = decode_datagram(data), _pymavlink(data)
    assert fast is not None and len(fast) == len(ref) == len(msgs)
    for f, r in zip(fast, ref, strict=True):
        assert f.get_type() == r.get_type()
        assert (f.get_srcSystem(), f.get_srcComponent()) == (sysid, compid)
        assert f.get_msgbuf() == bytes(r.get_msgbuf())
        for name in r.get_fieldnames():
            assert _same(getattr(f, name), getattr(r, name)), (f.get_type(), name)


@settings(max_examples=200, deadline=None)
@given(_ANY, st.integers(1, 255), st.integers(0, 255), st.integers(0, 255))
def test_every_hot_message_is_packed_as_pymavlink_packs_it(
    msg: Any, sysid: int, compid: int, seq: int
) -> None:
    """Every byte on any sequence number, also through a signing link (then pymavlink's)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    ref = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    ref.seq = seq
    assert pack(msg, mav) == bytes(msg.pack(ref))
    assert mav.seq == seq  # packing takes no sequence number: sending does
    for link in (mav, ref):
        link.signing.secret_key = bytes(range(32))
        link.signing.sign_outgoing = True
        link.signing.timestamp = 1000
    assert pack(msg, mav) == bytes(msg.pack(ref))


@settings(max_examples=150, deadline=None)
@given(_ANY, st.integers(0, 200), st.integers(0, 255))
def test_a_damaged_datagram_is_left_to_pymavlink_or_decoded_as_it_decodes_it(
    msg: Any, at: int, value: int
) -> None:
    """One byte changed anywhere: either a different valid frame both read the same, or
    (almost always) the CRC fails and pymavlink decides."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    data = bytearray(msg.pack(mav))
    data[at % len(data)] = value
    fast = decode_datagram(bytes(data))
    if fast is not None:
        ref = _pymavlink(bytes(data))
        assert [m.get_msgbuf() for m in fast] == [bytes(m.get_msgbuf()) for m in ref]


def test_what_it_does_not_decode_is_left_to_pymavlink() -> None:
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    text = bytes(mav.statustext_encode(4, b"hello").pack(mav))  # not a hot message
    assert decode_datagram(hb) is not None
    assert decode_datagram(text) is None and decode_datagram(hb + text) is None
    assert decode_datagram(hb[:-1]) is None  # truncated
    assert decode_datagram(b"\x00" + hb) is None  # a byte before the frame
    signer = M.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    assert decode_datagram(bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(signer))) is None
    v1 = M.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    assert struct.unpack_from("<B", bytes(v1.heartbeat_encode(2, 12, 0, 0, 4).pack(v1)))[0] in (
        0xFE,
        0xFD,
    )


@settings(max_examples=150, deadline=None)
@given(
    st.floats(0.0, 4.0e6),
    st.tuples(*[st.floats(width=32) | st.just(0.0)] * 3),
    st.integers(0, 255),
)
def test_the_setpoint_is_packed_as_pymavlink_packs_it(
    t_s: float, v: tuple[float, float, float], seq: int
) -> None:
    """Every byte, the zero truncation included (a zero velocity), at any sequence number;
    each frame the encoder sends takes the next one."""
    enc = Encoder(LinkConfig())
    enc.mav.seq = seq
    ref_mav = M.MAVLink(None, srcSystem=1, srcComponent=LinkConfig().own_compid)
    ref_mav.seq = seq
    ref = ref_mav.set_position_target_local_ned_encode(
        int(t_s * 1000) & 0xFFFFFFFF, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY_MASK,
        0.0, 0.0, 0.0, *v, 0.0, 0.0, 0.0, 0.0, 0.0,
    )  # fmt: skip
    assert enc.velocity_setpoint(t_s, np.array(v)) == bytes(ref.pack(ref_mav))
    assert enc.mav.seq == (seq + 1) % 256
    assert _pymavlink(enc.heartbeat())[0].get_seq() == (seq + 1) % 256
