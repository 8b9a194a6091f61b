"""The lean wire format v2 (vectors as float64 bytes, one finiteness check per message): round trips,
v1 payloads still readable with the same values, and every malformed v2 payload rejected naming the field."""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_ul8 import SENSORS
from exo_ul8.errors import DecodeError
from exo_ul8.messages import (
    CODECS,
    VERSION,
    BinaryV2,
    BoolVec,
    Cue,
    EStop,
    JointReference,
    MirrorTarget,
    PerSensor,
    SensorSample,
    Status,
    TorqueEstimate,
    Vec,
    specs,
)

# exo_ul8.messages filters this at import (inf * 0 = NaN is how a non-finite payload is found); pytest
# resets warning filters per test
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered in dot:RuntimeWarning")

TYPES = [SensorSample, TorqueEstimate, JointReference, MirrorTarget, Status, Cue, EStop]


def messages(seed: int = 0):
    rng = np.random.default_rng(seed)
    v = lambda n: rng.normal(size=n) * 10.0 ** rng.integers(-300, 300)  # noqa: E731
    return [
        SensorSample(arm="right", seq=3, t_ns=10, q=v(7), dq=v(7), wrench={s: v(6) for s in SENSORS},
                     flags={"upper": 0, "forearm": 1, "handle": 6}),
        TorqueEstimate(arm="left", seq=4, t_ns=11, scheme="B", gamma=v(7), contrib={s: v(7) for s in SENSORS},
                       comfort=v(7)),
        JointReference(arm="right", seq=5, t_ns=12, scheme="A", mode="admittance", q_ref=v(7), dq_ref=v(7),
                       limited=np.array([True, False] * 3 + [True])),
        MirrorTarget(arm="right", seq=6, t_ns=13, source_arm="left", q=v(7), dq=v(7),
                     clipped=np.array([False] * 6 + [True])),
        Status(arm="left", seq=7, t_ns=14, service="reference", state="hold", code="stale_torque", detail="x",
               counters={"rejected": 2}),
        Cue(arm="right", seq=8, t_ns=15, trial="t1", scheme="B", phase="reach", target=3, from_target=0,
            duration_s=3.0, position=v(3), subject="S2"),
        EStop(arm="both", seq=9, t_ns=16, engaged=True, source="operator", reason="test"),
    ]


def _same(a, b) -> None:
    """Field by field, bit for bit."""
    assert type(a) is type(b)
    for name in specs(type(a)):
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, dict):
            assert x.keys() == y.keys()
            for k in x:
                assert np.asarray(x[k]).tobytes() == np.asarray(y[k]).tobytes(), (name, k)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
        else:
            assert x == y, name


def test_v2_is_what_this_build_writes():
    assert VERSION == 2
    for m in messages():
        d = msgpack.unpackb(m.encode(), raw=False)
        assert d["v"] == 2
        for name, spec in specs(type(m)).items():
            if isinstance(spec.kind, (Vec, BoolVec)) or (isinstance(spec.kind, PerSensor)
                                                         and isinstance(spec.kind.item, Vec)):
                assert isinstance(d[name], bytes), name


@pytest.mark.parametrize("seed", range(5))
def test_v2_round_trip_is_bit_exact_and_gives_writable_float64(seed):
    for m in messages(seed):
        back = type(m).decode(m.encode())
        _same(m, back)
        for name in specs(type(m)):
            x = getattr(back, name)
            for arr in (x.values() if isinstance(x, dict) else [x]):
                if isinstance(arr, np.ndarray):
                    assert arr.flags.writeable and arr.dtype.isnative
                    arr[...] = arr  # a consumer may write into its arrays


@pytest.mark.parametrize("seed", range(3))
def test_v1_payloads_decode_to_the_same_values(seed):
    for m in messages(seed):
        _same(type(m).decode(CODECS[1].encode(m)), type(m).decode(m.encode()))


def test_json_form_stays_v1():
    for m in messages():
        d = m.to_dict()
        assert d["v"] == 1
        assert type(m).from_dict(d).encode() == m.encode()


def _v2(m) -> dict:
    return msgpack.unpackb(m.encode(), raw=False)


def _vector_fields(cls):
    return [n for n, sp in specs(cls).items() if isinstance(sp.kind, Vec)
            or (isinstance(sp.kind, PerSensor) and isinstance(sp.kind.item, Vec))]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_anywhere_is_rejected_naming_its_field(bad):
    for m in messages():
        d = _v2(m)
        for name in _vector_fields(type(m)):
            raw = bytearray(d[name])
            for pos in range(0, len(raw), 8 * 5):
                bad_raw = bytes(raw[:pos] + struct.pack("<d", bad) + raw[pos + 8:])
                with pytest.raises(DecodeError, match=name):
                    type(m).decode(msgpack.packb(dict(d, **{name: bad_raw}), use_bin_type=True))


def test_the_failing_sensor_is_named():
    m = messages()[0]
    d = _v2(m)
    raw = bytearray(d["wrench"])
    raw[8 * 6 * 2 + 8:8 * 6 * 2 + 16] = struct.pack("<d", math.nan)  # handle, fy
    with pytest.raises(DecodeError, match="wrench.handle"):
        SensorSample.decode(msgpack.packb(dict(d, wrench=bytes(raw)), use_bin_type=True))


def test_large_finite_values_whose_sum_overflows_are_accepted():
    m = SensorSample(arm="right", seq=0, t_ns=0, q=np.full(7, 1.7e308), dq=np.full(7, 1.7e308))
    back = SensorSample.decode(m.encode())
    assert np.array_equal(back.q, m.q)


def test_specific_v2_malformations_name_the_field():
    d = _v2(messages()[0])
    cases = {
        "q": b"\x00" * 48,  # 6 floats
        "dq": [0.0] * 7,  # a v1 list in a v2 payload
        "wrench": b"\x00" * (8 * 17),
        "flags": {"upper": 0, "forearm": 0, "handle": 0},  # a v1 map in a v2 payload
        "seq": -3,
        "arm": "middle",
    }
    for name, value in cases.items():
        with pytest.raises(DecodeError, match=name):
            SensorSample.decode(msgpack.packb(dict(d, **{name: value}), use_bin_type=True))
    j = _v2(messages()[2])
    for value in (b"\x02" * 7, b"\x01" * 6, [True] * 7, "1111111"):
        with pytest.raises(DecodeError, match="limited"):
            JointReference.decode(msgpack.packb(dict(j, limited=value), use_bin_type=True))
    for k in list(d):
        with pytest.raises(DecodeError, match=repr(k)):
            SensorSample.decode(msgpack.packb({x: y for x, y in d.items() if x != k}, use_bin_type=True))


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True),
                  st.text(max_size=8), st.binary(max_size=200))


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(range(len(TYPES))), st.data())
def test_mutating_one_field_of_a_v2_message_raises_only_decode_error(idx, data):
    m = messages()[idx]
    d = _v2(m)
    name = data.draw(st.sampled_from(sorted(d)))
    if data.draw(st.booleans()) and isinstance(d[name], bytes):  # same length, random bytes (NaN patterns...)
        d[name] = data.draw(st.binary(min_size=len(d[name]), max_size=len(d[name])))
    else:
        d[name] = data.draw(_leaf)
    try:
        back = type(m).decode(msgpack.packb(d, use_bin_type=True))
    except DecodeError:
        return
    for val in back.to_dict().values():  # anything accepted is fully valid
        if isinstance(val, list):
            assert all(not isinstance(x, float) or math.isfinite(x) for x in np.ravel(np.array(val, dtype=object)))
    assert type(type(m).decode(back.encode())) is type(m)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(TYPES), st.binary(max_size=400))
def test_arbitrary_bytes_raise_only_decode_error(cls, payload):
    try:
        cls.decode(payload)
    except DecodeError:
        pass


def test_codec_plans_are_per_class():
    c = BinaryV2()
    assert c._plan(SensorSample)[1] == 7 + 7 + 3 * 6
    assert c._plan(TorqueEstimate)[1] == 7 + 3 * 7 + 7


# ------------------------------------------------------------------ compiled decoder / encoder
def _generic_or_error(cls, d):
    try:
        return CODECS[2]._from_dict(cls, d)
    except DecodeError as e:
        return e


@pytest.mark.parametrize("seed", range(3))
def test_compiled_encoder_gives_the_generic_dict(seed):
    c = CODECS[2]
    for m in messages(seed):
        fast, generic = c.to_dict(m), c._to_dict(m)
        assert list(fast) == list(generic) and fast == generic
        m.run = 77
        assert c.to_dict(m) == c._to_dict(m) and "run" in c.to_dict(m)


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(range(len(TYPES))), st.data())
def test_compiled_decoder_agrees_with_the_generic_one(idx, data):
    """Valid or mutated (one field replaced by a leaf, or random bytes of the same length, or left out):
    the compiled decoder (with its fallback) gives the generic decoder's message, bit for bit, or the
    same DecodeError."""
    m = messages(data.draw(st.integers(0, 3)))[idx]
    d = _v2(m)
    how = data.draw(st.sampled_from(["none", "leaf", "bytes", "drop", "run"]))
    name = data.draw(st.sampled_from(sorted(k for k in d if k != "v")))  # the version: Message.from_dict's
    if how == "leaf":
        d[name] = data.draw(_leaf)
    elif how == "bytes" and isinstance(d[name], bytes):
        d[name] = data.draw(st.binary(min_size=len(d[name]), max_size=len(d[name])))
    elif how == "drop":
        del d[name]
    elif how == "run":
        d["run"] = data.draw(st.one_of(st.integers(-5, 2**64), st.booleans(), st.floats()))
    want = _generic_or_error(type(m), d)
    try:
        got = type(m).from_dict(d)
    except DecodeError as e:
        assert isinstance(want, DecodeError) and str(e) == str(want)
        return
    assert not isinstance(want, DecodeError), want
    _same(got, want)


def test_compiled_decoder_returns_fresh_writable_float64_arrays():
    m = messages()[0]
    back = SensorSample.decode(m.encode())
    assert back.q.flags.writeable and back.q.dtype == np.float64
    assert back.q.base is back.wrench["handle"].base is not None  # one array for the message, as the generic decoder
    assert back.flags == m.flags and back.run == 0


def test_compiled_codec_of_a_message_with_other_kinds_falls_back_where_it_must():
    """A message with kinds the contract does not use today (a per-sensor string, a float, a bool, an
    optional string) round-trips through the compiled encoder and decoder exactly as through the generic ones."""
    from exo_ul8.messages import Bool, Float, Message, Str, message, wire

    @message
    class Probe(Message):
        names: dict = wire(PerSensor(Str()), "", "per-sensor text")
        gain: float = wire(Float(), "1", "a gain")
        on: bool = wire(Bool(), "", "a switch")
        note: str = wire(Str(), "", "optional text", default="", optional=True)

    c = CODECS[2]
    m = Probe(arm="right", seq=1, t_ns=2, names={s: s.upper() for s in SENSORS}, gain=0.5, on=True, note="hi")
    d = c.to_dict(m)
    assert d == c._to_dict(m)
    _same(c.from_dict(Probe, d), c._from_dict(Probe, d))
    _same(Probe.decode(m.encode()), m)
    m.note = ""  # optional at its default: left out, decodes to it
    assert "note" not in c.to_dict(m) and Probe.decode(m.encode()).note == ""
