"""Messages of the contract: msgpack maps with explicit keys.

Units are SI (rad, rad/s, N, N·m, s); ``t_ns`` is an integer time in nanoseconds on the one sample
clock both arms share (docs/safety.md); ``seq`` is the cycle counter set by sensor_io; ``run`` names
the producer process (:mod:`exo_ul8.runs`; 0 = unknown: optional, so recordings made before it decode).

Each field is declared once, as one line of its message's dataclass::

    q: np.ndarray = wire(VEC7, "rad", "measured joint positions j1..j7")

naming its :class:`Kind` (how its value is validated and what it is in the JSON form: int, str-enum,
float, bool, vec(n), bool-vec(n), per-sensor, counters), its unit and its meaning. From that
declaration come the dataclass, the validating decoder (:meth:`Message.decode`), the encoder
(:meth:`Message.encode`, through the wire :class:`Codec`) and the JSON Schema of the JSON form
(:func:`json_schema`, draft 2020-12, used by the recorder and viewers).

``decode`` validates everything (map, version, keys, types, lengths, finiteness, enums) and raises
:class:`exo_ul8.errors.DecodeError` naming the offending field; it never returns a half-valid message.
Vector fields are ``numpy.ndarray`` of float64 after decoding (bools for bool-vec fields).

The wire format is the codec's: v1 (:class:`MsgpackV1`) is a msgpack map ``{"v": 1, field: value}``
in declaration order with vectors as lists of numbers. Another wire version (e.g. vectors as float64
bytes) is a new :class:`Codec` registered in :data:`CODECS`, not a re-declaration of the fields; a
field added later is one line with ``optional=True`` (a payload without it decodes to the default).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from dataclasses import MISSING as MISSING_FIELD
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, NoReturn, TypeVar, dataclass_transform

import msgpack
import numpy as np

from exo_ul8 import ARMS, N_JOINTS, SENSORS
from exo_ul8.errors import ConfigError, DecodeError

VERSION = 2  #: the wire version this build writes (reads 1 and 2)

# SensorSample.flags bits (per sensor)
FLAG_SATURATED = 1 << 0  #: a gauge near the int16 rails or a component beyond the calibrated range
FLAG_STALE = 1 << 1  #: no fresh reply from the device within its timeout
FLAG_DEVICE_ERROR = 1 << 2  #: the device reported an error in its status word / EMCY / bus error
FLAG_NAMES = {FLAG_SATURATED: "saturated", FLAG_STALE: "stale", FLAG_DEVICE_ERROR: "device_error"}

SCHEMES = ("A", "B")
MODES = ("admittance", "mirror", "hold")
STATES = ("ok", "hold", "fault")
PHASES = ("familiarize", "reach", "return", "rest", "done")

_INT_MAX = 2**63 - 1


def flag_names(bits: int) -> list[str]:
    """Human names of the set flag bits."""
    return [name for bit, name in FLAG_NAMES.items() if bits & bit]


# --------------------------------------------------------------------------- value checkers (JSON form -> value)
def _fail(msg: str) -> NoReturn:
    raise DecodeError(msg)


def _int(name: str, v: Any, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not (lo <= v <= _INT_MAX):
        _fail(f"field {name!r}: expected an integer >= {lo}, got {v!r:.60}")
    return v


def _str(name: str, v: Any, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        _fail(f"field {name!r}: expected a string, got {type(v).__name__}")
    if choices is not None and v not in choices:
        _fail(f"field {name!r}: {v!r} is not one of {choices}")
    return v


def _vec(name: str, v: Any, n: int) -> np.ndarray:
    if type(v) is not list or len(v) != n:
        got = len(v) if isinstance(v, (list, tuple)) else type(v).__name__
        _fail(f"field {name!r}: expected a list of {n} numbers, got {got}")
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        _fail(f"field {name!r}: an element is not a number")
    if any(x.__class__ is bool for x in v) or a.shape != (n,):
        _fail(f"field {name!r}: an element is not a number")
    if not math.isfinite(a.sum()) and not np.isfinite(a).all():
        _fail(f"field {name!r}: non-finite value in {a.tolist()}")
    return a


def _bools(name: str, v: Any, n: int) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(isinstance(x, bool) for x in v):
        _fail(f"field {name!r}: expected a list of {n} booleans")
    return np.array(v, dtype=bool)


def _float(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(f"field {name!r}: expected a finite number, got {v!r:.40}")
    return float(v)


def _per_sensor(name: str, v: Any, check) -> dict:
    if not isinstance(v, dict) or set(v) != set(SENSORS):
        keys = sorted(map(str, v)) if isinstance(v, dict) else type(v).__name__
        _fail(f"field {name!r}: expected a map with keys {list(SENSORS)}, got {keys}")
    return {s: check(f"{name}.{s}", v[s]) for s in SENSORS}


def _counters(name: str, v: Any) -> dict[str, int]:
    if not isinstance(v, dict):
        _fail(f"field {name!r}: expected a map of counters")
    out = {}
    for k, c in v.items():
        out[_str(f"{name} key", k)] = _int(f"{name}.{k}", c)
    return out


def _enc(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _enc(x) for k, x in v.items()}
    return v


# --------------------------------------------------------------------------- kinds
class Kind:
    """The kind of a field: how its JSON-form value is validated into the Python value
    (:meth:`check`, DecodeError naming the field), how the value goes back to the JSON form
    (:meth:`plain`), its JSON Schema and its default."""

    def check(self, name: str, v: Any) -> Any:
        raise NotImplementedError

    def plain(self, v: Any) -> Any:
        return _enc(v)

    def schema(self) -> dict[str, Any]:
        raise NotImplementedError

    def default(self) -> Any:
        raise NotImplementedError


@dataclass(frozen=True)
class Int(Kind):
    """An integer >= ``lo``."""

    lo: int = 0

    def check(self, name: str, v: Any) -> int:
        return _int(name, v, self.lo)

    def schema(self) -> dict[str, Any]:
        return {"type": "integer", "minimum": self.lo}

    def default(self) -> int:
        return self.lo


@dataclass(frozen=True)
class Str(Kind):
    """A string, one of ``choices`` when given (an enum)."""

    choices: tuple[str, ...] | None = None

    def check(self, name: str, v: Any) -> str:
        return _str(name, v, self.choices)

    def schema(self) -> dict[str, Any]:
        return {"type": "string"} if self.choices is None else {"type": "string", "enum": list(self.choices)}

    def default(self) -> str:
        return "" if self.choices is None else self.choices[0]


@dataclass(frozen=True)
class Float(Kind):
    """A finite number."""

    def check(self, name: str, v: Any) -> float:
        return _float(name, v)

    def schema(self) -> dict[str, Any]:
        return {"type": "number"}

    def default(self) -> float:
        return 0.0


@dataclass(frozen=True)
class Bool(Kind):
    """A boolean."""

    def check(self, name: str, v: Any) -> bool:
        if not isinstance(v, bool):
            _fail(f"field {name!r}: expected a boolean, got {v!r:.40}")
        return v

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}

    def default(self) -> bool:
        return False


@dataclass(frozen=True)
class Vec(Kind):
    """``n`` finite numbers: a float64 ``numpy.ndarray`` (n,)."""

    n: int

    def check(self, name: str, v: Any) -> np.ndarray:
        return _vec(name, v, self.n)

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": {"type": "number"}, "minItems": self.n, "maxItems": self.n}

    def default(self) -> np.ndarray:
        return np.zeros(self.n)


@dataclass(frozen=True)
class BoolVec(Kind):
    """``n`` booleans: a bool ``numpy.ndarray`` (n,)."""

    n: int

    def check(self, name: str, v: Any) -> np.ndarray:
        return _bools(name, v, self.n)

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": {"type": "boolean"}, "minItems": self.n, "maxItems": self.n}

    def default(self) -> np.ndarray:
        return np.zeros(self.n, dtype=bool)


@dataclass(frozen=True)
class PerSensor(Kind):
    """A map with exactly the keys :data:`exo_ul8.SENSORS`, each value of kind ``item``."""

    item: Kind

    def check(self, name: str, v: Any) -> dict[str, Any]:
        return _per_sensor(name, v, self.item.check)

    def schema(self) -> dict[str, Any]:
        return {"type": "object", "properties": {s: self.item.schema() for s in SENSORS},
                "required": list(SENSORS), "additionalProperties": False}

    def default(self) -> dict[str, Any]:
        return {s: self.item.default() for s in SENSORS}


@dataclass(frozen=True)
class Counters(Kind):
    """A map of names to integer counts >= 0."""

    def check(self, name: str, v: Any) -> dict[str, int]:
        return _counters(name, v)

    def schema(self) -> dict[str, Any]:
        return {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}}

    def default(self) -> dict[str, int]:
        return {}


ARM = Str(ARMS)
ARM_OR_BOTH = Str((*ARMS, "both"))
COUNT = Int(0)
TEXT = Str()
VEC7 = Vec(N_JOINTS)
BOOL7 = BoolVec(N_JOINTS)


# --------------------------------------------------------------------------- field declaration
@dataclass(frozen=True)
class Spec:
    """The declaration of one field: its kind, unit ("" if none), meaning, and whether a payload may
    lack it (a field added after v1: the payload decodes to the default)."""

    kind: Kind
    unit: str = ""
    doc: str = ""
    optional: bool = False


_SPEC = "exo_ul8.spec"
_NO_DEFAULT = object()


def wire(kind: Kind, unit: str = "", doc: str = "", *, default: Any = None, optional: bool = False,
         required: bool = False) -> Any:
    """Declare a message field (one line of the message's dataclass). ``default``: a value, a
    zero-argument callable, or None for the kind's default; ``required``: a constructor argument
    without default (the header)."""
    meta = {_SPEC: Spec(kind, unit, doc, optional)}
    if required:
        return field(metadata=meta)
    if default is None:
        return field(default_factory=kind.default, metadata=meta)
    if callable(default):
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


def specs(cls: type[Message]) -> dict[str, Spec]:
    """Field name -> :class:`Spec` of a message class, in declaration (= wire) order."""
    return cls._SPECS


M = TypeVar("M", bound="Message")


@dataclass_transform()
def message(cls: type[M]) -> type[M]:
    """Class decorator of a contract message: the dataclass, and the decoder's table from the
    declared fields."""
    out = dataclass(slots=True)(cls)
    out._SPECS = {f.name: f.metadata[_SPEC] for f in fields(out)}
    out._CHECKS = {n: (s.kind.check, s.optional) for n, s in out._SPECS.items()}
    return out


# --------------------------------------------------------------------------- wire codecs
class Codec:
    """Bytes <-> message. A codec maps each field through its kind (:meth:`pack` / :meth:`unpack`);
    another wire version overrides those for the kinds it carries differently."""

    version: int = VERSION

    def pack(self, spec: Spec, v: Any) -> Any:
        return spec.kind.plain(v)

    def unpack(self, name: str, spec: Spec, raw: Any) -> Any:
        return spec.kind.check(name, raw)

    def to_dict(self, msg: Message) -> dict[str, Any]:
        d: dict[str, Any] = {"v": self.version}
        for name, spec in msg._SPECS.items():
            v = getattr(msg, name)
            if spec.optional and isinstance(v, (int, str)) and v == spec.kind.default():
                continue  # an optional scalar at its default is left out: such a message has the bytes it had before
            d[name] = self.pack(spec, v)
        return d

    def from_dict(self, cls: type[M], d: dict[str, Any]) -> M:
        kw = {}
        for name, spec in cls._SPECS.items():
            if name not in d:
                if spec.optional:
                    continue
                _fail(f"{cls.__name__}: missing field {name!r}")
            kw[name] = self.unpack(name, spec, d[name])
        return cls(**kw)

    def encode(self, msg: Message) -> bytes:
        return msgpack.packb(self.to_dict(msg), use_bin_type=True)


class MsgpackV1(Codec):
    """v1: a msgpack map ``{"v": 1, field: value, ...}`` in declaration order; vectors as lists of
    numbers, per-sensor values as maps (the JSON form of :func:`json_schema`)."""

    version = 1

    def from_dict(self, cls: type[M], d: dict[str, Any]) -> M:
        kw = {}
        for name, (check, optional) in cls._CHECKS.items():  # the hot path: each kind's check, unwrapped
            if name not in d:
                if optional:
                    continue
                _fail(f"{cls.__name__}: missing field {name!r}")
            kw[name] = check(name, d[name])
        return cls(**kw)


_F64 = np.dtype("<f8")
# the v2 finiteness check multiplies by 0: inf * 0 is NaN by design (the payload is then rejected), not a bug
warnings.filterwarnings("ignore", "invalid value encountered in dot", RuntimeWarning, module=__name__)
_BOOL_BYTES_DELETE = b"\x00\x01"


class BinaryV2(Codec):
    """v2, the lean wire format: a msgpack map ``{"v": 2, field: value}`` in declaration order where

    * a vector (:class:`Vec` n) is ``bin`` of n little-endian float64 (8n bytes);
    * a per-sensor vector (``PerSensor(Vec(n))``) is one ``bin`` of the sensors' vectors in
      :data:`exo_ul8.SENSORS` order (3 x 8n bytes);
    * a bool vector (:class:`BoolVec` n) is ``bin`` of n bytes, each 0 or 1;
    * another per-sensor value is a list in SENSORS order (e.g. ``flags``: 3 integers);
    * every other field is as in v1.

    Decoding checks every field's type and length (naming the field), then reads all float64 bytes of
    the message with one ``np.frombuffer`` and checks finiteness once for the whole message (naming
    the first non-finite field when it fails); the vectors it returns are views of one fresh, writable
    float64 array. The JSON form (:meth:`Message.to_dict`, the recorder's schema, viewers) stays v1's.
    """

    version = 2

    def __init__(self) -> None:
        self._plans: dict[type, tuple] = {}
        self._zero: dict[int, np.ndarray] = {}
        self._fast_dec: dict[type, Callable[[dict[str, Any]], Any]] = {}
        self._fast_enc: dict[type, Callable[[Any], dict[str, Any]]] = {}

    def _zeros(self, n: int) -> np.ndarray:
        z = self._zero.get(n)
        if z is None:
            z = self._zero[n] = np.zeros(n)
        return z

    # -- per-class plans (computed once per message class)
    def _plan(self, cls: type[Message]) -> tuple:
        plan = self._plans.get(cls)
        if plan is not None:
            return plan
        fields_: list[tuple[str, str, Spec, Any]] = []  # (name, op, spec, the op's argument)
        offset = 0
        for name, spec in cls._SPECS.items():
            k = spec.kind
            if isinstance(k, Vec):
                fields_.append((name, "vec", spec, (offset, k.n)))
                offset += k.n
            elif isinstance(k, PerSensor) and isinstance(k.item, Vec):
                fields_.append((name, "svec", spec, (offset, k.item.n)))
                offset += len(SENSORS) * k.item.n
            elif isinstance(k, BoolVec):
                fields_.append((name, "bools", spec, k.n))
            elif isinstance(k, PerSensor):
                fields_.append((name, "slist", spec, (k.item.check, tuple(f"{name}.{x}" for x in SENSORS))))
            else:
                fields_.append((name, "plain", spec, k.check))
        plan = (tuple(fields_), offset)
        self._plans[cls] = plan
        return plan

    # -- encode
    def to_dict(self, msg: Message) -> dict[str, Any]:
        fast = self._fast_enc.get(type(msg))
        if fast is None:
            fast = self._fast_enc[type(msg)] = _compile_encoder(self, type(msg))
        return fast(msg)

    def _to_dict(self, msg: Message) -> dict[str, Any]:
        """The generic encoder (the compiled one, :func:`_compile_encoder`, is straight-line code for it)."""
        d: dict[str, Any] = {"v": 2}
        for name, op, spec, _x in self._plan(type(msg))[0]:
            v = getattr(msg, name)
            if op == "vec":
                d[name] = np.asarray(v, dtype=_F64).tobytes()
            elif op == "svec":
                d[name] = b"".join([np.asarray(v[s], dtype=_F64).tobytes() for s in SENSORS])
            elif op == "bools":
                d[name] = np.asarray(v, dtype=bool).tobytes()
            elif op == "slist":
                d[name] = [spec.kind.item.plain(v[s]) for s in SENSORS]
            elif spec.optional and isinstance(v, (int, str)) and v == spec.kind.default():
                continue  # as v1: an optional scalar at its default stays off the wire (decodes to it)
            else:
                d[name] = spec.kind.plain(v)
        return d

    # -- decode
    def from_dict(self, cls: type[M], d: dict[str, Any]) -> M:
        fast = self._fast_dec.get(cls)
        if fast is None:
            fast = self._fast_dec[cls] = _compile_decoder(self, cls)
        msg = fast(d)
        # the compiled decoder takes only payloads it can accept with certainty; anything else (a bad
        # payload, an unusual but valid one) goes through the generic decoder, which names the bad field
        return msg if msg is not None else self._from_dict(cls, d)

    def _from_dict(self, cls: type[M], d: dict[str, Any]) -> M:
        """The generic decoder: every check, with an error naming the field."""
        fields_, n_floats = self._plan(cls)
        kw: dict[str, Any] = {}
        blobs: list[bytes] = []
        vecs: list[tuple[str, str, tuple[int, int]]] = []
        for name, op, spec, x in fields_:
            if name not in d:
                if spec.optional:
                    if op in ("vec", "svec"):
                        kw[name] = spec.kind.default()
                    continue
                _fail(f"{cls.__name__}: missing field {name!r}")
            raw = d[name]
            if op == "vec" or op == "svec":
                want = 8 * x[1] * (len(SENSORS) if op == "svec" else 1)
                if raw.__class__ is not bytes or len(raw) != want:
                    got = f"{len(raw)} bytes" if isinstance(raw, bytes) else type(raw).__name__
                    _fail(f"field {name!r}: expected {want} bytes of float64, got {got}")
                blobs.append(raw)
                vecs.append((name, op, x))
            elif op == "bools":
                if raw.__class__ is not bytes or len(raw) != x or raw.translate(None, _BOOL_BYTES_DELETE):
                    _fail(f"field {name!r}: expected {x} bytes, each 0 or 1")
                kw[name] = np.frombuffer(raw, dtype=bool).copy()
            elif op == "slist":
                if raw.__class__ is not list or len(raw) != len(SENSORS):
                    _fail(f"field {name!r}: expected a list of {len(SENSORS)} values in the order {list(SENSORS)}")
                check, names = x
                kw[name] = {s: check(names[i], raw[i]) for i, s in enumerate(SENSORS)}
            else:
                kw[name] = x(name, raw)
        if blobs:
            a = np.frombuffer(b"".join(blobs), dtype=_F64)
            a = a.copy() if _F64.isnative else a.astype(np.float64)  # one fresh, writable, native array
            # one check for the whole message: 0 * x is 0 for every finite x and NaN for inf / NaN, and
            # (unlike a sum) cannot overflow
            if not math.isfinite(np.dot(a, self._zeros(a.size))):
                for name, op, (off, n) in vecs:
                    m = n * (len(SENSORS) if op == "svec" else 1)
                    ok = np.isfinite(a[off:off + m])
                    if not ok.all():
                        where = name if op == "vec" else f"{name}.{SENSORS[int(np.argmin(ok)) // n]}"
                        _fail(f"field {where!r}: non-finite value")
            for name, op, (off, n) in vecs:
                if op == "vec":
                    kw[name] = a[off:off + n]
                else:
                    kw[name] = {SENSORS[0]: a[off:off + n], SENSORS[1]: a[off + n:off + 2 * n],
                                SENSORS[2]: a[off + 2 * n:off + 3 * n]}
        return cls(**kw)


def _compile_decoder(codec: BinaryV2, cls: type[M]) -> Callable[[dict[str, Any]], M | None]:
    """A straight-line decoder of ``cls`` for v2 payloads (generated once per class): the happy path of
    :meth:`BinaryV2._from_dict` with the same results, returning None as soon as a value is not of the
    exact type and range it accepts without doubt (then the generic decoder runs and names the field).
    Checks per field: exact type (``int``/``str``/``float``/``bool``/``bytes``/``list``, so bools are not
    ints), range or enum, byte length; one ``np.frombuffer`` of all float64 bytes and one finiteness
    check for the whole message, as the generic decoder."""
    fields_, n_floats = codec._plan(cls)
    dflt = {f.name: f for f in fields(cls)}
    env: dict[str, Any] = {"_cls": cls, "_np": np, "_F64": _F64, "_isfinite": math.isfinite, "_MISSING": _NO_DEFAULT,
                           "_INT_MAX": _INT_MAX, "_zeros": codec._zeros(max(n_floats, 1)), "_BD": _BOOL_BYTES_DELETE,
                           "_bool": bool}
    lines = ["def _dec(d):", "    get = d.get"]
    args: list[str] = []
    blobs: list[str] = []
    views: dict[str, str] = {}
    for i, (name, op, spec, x) in enumerate(fields_):
        v = f"v{i}"
        lines.append(f"    {v} = get({name!r}, _MISSING)")
        if spec.optional:
            f = dflt[name]
            if op in ("vec", "svec") or f.default is MISSING_FIELD:
                lines.append(f"    if {v} is _MISSING: return None")
            else:
                env[f"_d{i}"] = f.default  # what the dataclass gives when the generic decoder leaves it out
                lines.append(f"    if {v} is _MISSING: {v} = _d{i}")
        else:
            lines.append(f"    if {v} is _MISSING: return None")
        pre = "    el" if spec.optional and op not in ("vec", "svec") and dflt[name].default is not MISSING_FIELD \
            else "    "
        k = spec.kind
        if op in ("vec", "svec"):
            off, n = x
            m = n * (len(SENSORS) if op == "svec" else 1)
            lines.append(f"    if {v}.__class__ is not bytes or len({v}) != {8 * m}: return None")
            blobs.append(v)
            if op == "vec":
                views[name] = f"a[{off}:{off + n}]"
            else:
                views[name] = "{" + ", ".join(f"{sn!r}: a[{off + j * n}:{off + (j + 1) * n}]"
                                              for j, sn in enumerate(SENSORS)) + "}"
            args.append(f"__{name}")
        elif op == "bools":
            lines.append(f"    if {v}.__class__ is not bytes or len({v}) != {x} or {v}.translate(None, _BD):"
                         " return None")
            lines.append(f"    {v} = _np.frombuffer({v}, dtype=_bool).copy()")
            args.append(v)
        elif op == "slist" and isinstance(k, PerSensor) and isinstance(k.item, Int):
            lo = k.item.lo
            lines.append(f"    if {v}.__class__ is not list or len({v}) != {len(SENSORS)}: return None")
            for j in range(len(SENSORS)):
                lines.append(f"    if {v}[{j}].__class__ is not int or not ({lo} <= {v}[{j}] <= _INT_MAX): return None")
            lines.append(f"    {v} = {{" + ", ".join(f"{sn!r}: {v}[{j}]" for j, sn in enumerate(SENSORS)) + "}")
            args.append(v)
        elif op == "plain" and isinstance(k, Int):
            lines.append(f"{pre}if {v}.__class__ is not int or not ({k.lo} <= {v} <= _INT_MAX): return None")
            args.append(v)
        elif op == "plain" and isinstance(k, Str):
            if k.choices is None:
                lines.append(f"{pre}if {v}.__class__ is not str: return None")
            else:
                env[f"_c{i}"] = frozenset(k.choices)
                lines.append(f"{pre}if {v}.__class__ is not str or {v} not in _c{i}: return None")
            args.append(v)
        elif op == "plain" and isinstance(k, Float):
            lines.append(f"{pre}if {v}.__class__ is not float or not _isfinite({v}): return None")
            args.append(v)
        elif op == "plain" and isinstance(k, Bool):
            lines.append(f"{pre}if {v}.__class__ is not bool: return None")
            args.append(v)
        elif op == "slist":  # a per-sensor list of another kind: the generic decoder
            lines.append("    return None")
            args.append(v)
        else:  # another kind (counters, ...): its own check (it raises DecodeError naming the field)
            env[f"_k{i}"] = k.check
            lines.append(f"    {v} = _k{i}({name!r}, {v})")
            args.append(v)
    if blobs:
        lines.append("    a = _np.frombuffer(" + " + ".join(blobs) + ", dtype=_F64)")
        lines.append("    a = a.copy()" if _F64.isnative else "    a = a.astype(_np.float64)")
        lines.append("    if not _isfinite(a.dot(_zeros)): return None")
        for name, expr in views.items():
            lines.append(f"    __{name} = {expr}")
    lines.append("    return _cls(" + ", ".join(args) + ")")
    exec("\n".join(lines), env)  # noqa: S102 - code generated from the field declarations above, no input
    return env["_dec"]


def _compile_encoder(codec: BinaryV2, cls: type[Message]) -> Callable[[Message], dict[str, Any]]:
    """A straight-line :meth:`BinaryV2._to_dict` of ``cls`` (generated once per class): the same dict,
    key for key and byte for byte. A value already of the type it goes out as skips the conversion (a
    float64 / bool ``ndarray``: its ``tobytes()``, which is what ``asarray(...).tobytes()`` gives it; an
    ``int``/``str``/``float``/``bool`` for a kind whose :meth:`Kind.plain` is the default: itself, which
    is what that ``plain`` returns for it); anything else takes the generic conversion."""
    fields_, _n = codec._plan(cls)
    env: dict[str, Any] = {"_np": np, "_F64": _F64, "_bool": bool, "_b": b"".join, "_nd": np.ndarray,
                           "_BOOL": np.dtype(bool), "_S": frozenset((int, str, float, bool))}

    def vec(v: str, dtype: str, dt: str) -> str:
        return (f"({v}.tobytes() if {v}.__class__ is _nd and {v}.dtype is {dt} "
                f"else _np.asarray({v}, dtype={dtype}).tobytes())")

    def plain(i: int, v: str, kind: Kind) -> str:
        if type(kind).plain is Kind.plain:
            return f"({v} if {v}.__class__ in _S else _p{i}({v}))"
        return f"_p{i}({v})"

    lines = ["def _enc(m):", "    d = {'v': 2}"]
    for i, (name, op, spec, _x) in enumerate(fields_):
        v = f"v{i}"
        lines.append(f"    {v} = m.{name}")
        if op == "vec":
            lines.append(f"    d[{name!r}] = {vec(v, '_F64', '_F64')}")
        elif op == "svec":
            parts = []
            for j, sn in enumerate(SENSORS):
                lines.append(f"    {v}_{j} = {v}[{sn!r}]")
                parts.append(vec(f"{v}_{j}", "_F64", "_F64"))
            lines.append(f"    d[{name!r}] = _b([" + ", ".join(parts) + "])")
        elif op == "bools":
            lines.append(f"    d[{name!r}] = {vec(v, '_bool', '_BOOL')}")
        elif op == "slist":
            env[f"_p{i}"] = spec.kind.item.plain
            items = []
            for j, sn in enumerate(SENSORS):
                lines.append(f"    {v}_{j} = {v}[{sn!r}]")
                items.append(plain(i, f"{v}_{j}", spec.kind.item))
            lines.append(f"    d[{name!r}] = [" + ", ".join(items) + "]")
        else:
            env[f"_p{i}"] = spec.kind.plain
            if spec.optional:
                env[f"_d{i}"] = spec.kind.default()
                lines.append(f"    if not (isinstance({v}, (int, str)) and {v} == _d{i}): d[{name!r}] = "
                             f"{plain(i, v, spec.kind)}")
            else:
                lines.append(f"    d[{name!r}] = {plain(i, v, spec.kind)}")
    lines.append("    return d")
    exec("\n".join(lines), env)  # noqa: S102 - code generated from the field declarations above, no input
    return env["_enc"]


#: the codec of each wire version this build reads; :data:`CODEC` writes the wire, :data:`JSON_CODEC`
#: gives the JSON form (:meth:`Message.to_dict`: plain lists, as the schema and the viewers read it)
CODECS: dict[int, Codec] = {1: MsgpackV1(), 2: BinaryV2()}
JSON_CODEC: Codec = CODECS[1]
#: ``EXO_WIRE_VERSION=1`` makes a process write v1 (a lab upgrading one host at a time, or a v1 recording
#: for older tools); every build of this contract reads both
WIRE_VERSION_ENV = "EXO_WIRE_VERSION"


def _write_codec() -> Codec:
    raw = os.environ.get(WIRE_VERSION_ENV, "").strip()
    if not raw:
        return CODECS[VERSION]
    if not raw.isdigit() or int(raw) not in CODECS:
        raise ConfigError(f"{WIRE_VERSION_ENV}={raw!r}: not a wire version this build writes ({sorted(CODECS)})")
    return CODECS[int(raw)]


CODEC: Codec = _write_codec()


# --------------------------------------------------------------------------- base
@dataclass(slots=True)
class Message:
    """Common header: ``arm``, ``seq`` (cycle counter), ``t_ns`` (sample time, ns), ``run`` (producer run
    id, stamped by the publisher; 0 = unknown)."""

    arm: str = wire(ARM, "", "the arm this message is about", required=True)
    seq: int = wire(COUNT, "", "cycle counter set by sensor_io", required=True)
    t_ns: int = wire(COUNT, "ns", "sample time on the one clock both arms share (docs/safety.md)", required=True)
    run: int = wire(COUNT, "", "producer run id: random per producer process, 0 = unknown", default=0, optional=True)

    _SPECS: ClassVar[dict[str, Spec]] = {}
    _CHECKS: ClassVar[dict[str, tuple[Callable[[str, Any], Any], bool]]] = {}

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (plain lists, maps and scalars, v1's), with ``"v"``."""
        return JSON_CODEC.to_dict(self)

    def encode(self) -> bytes:
        """The wire bytes of this message (:data:`CODEC`)."""
        return CODEC.encode(self)

    @classmethod
    def from_dict(cls: type[M], d: Any) -> M:
        if not isinstance(d, dict):
            _fail(f"{cls.__name__}: payload is not a map but {type(d).__name__}")
        if "v" not in d:
            _fail(f"{cls.__name__}: missing field 'v'")
        v = d["v"]
        codec = None if isinstance(v, bool) or not isinstance(v, int) else CODECS.get(v)
        if codec is None:
            raise DecodeError(f"{cls.__name__}: unknown schema version v={v!r:.20} (this build speaks v={VERSION})")
        return codec.from_dict(cls, d)

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """Validate and decode ``payload``; raise DecodeError naming the bad field."""
        try:
            d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
        except Exception as e:  # msgpack raises several unrelated types
            raise DecodeError(f"{cls.__name__}: payload is not msgpack ({type(e).__name__}: {e})") from None
        return cls.from_dict(d)


def _flag_doc() -> str:
    return "bits: " + ", ".join(f"{bit} {name}" for bit, name in FLAG_NAMES.items())


@message
class SensorSample(Message):
    """What the hardware measured. ``wrench[s]`` is the bias-removed, payload-compensated
    human-applied wrench [fx fy fz tx ty tz] (N, N·m) in sensor ``s``'s frame."""

    q: np.ndarray = wire(VEC7, "rad", "measured joint positions j1..j7")
    dq: np.ndarray = wire(VEC7, "rad/s", "measured joint velocities j1..j7")
    wrench: dict[str, np.ndarray] = wire(PerSensor(Vec(6)), "N, N·m", "bias-removed, payload-compensated "
                                         "human-applied wrench [fx fy fz tx ty tz] per sensor, in its frame")
    flags: dict[str, int] = wire(PerSensor(COUNT), "", "sensor flags per sensor, " + _flag_doc())

    @property
    def any_flag(self) -> int:
        out = 0
        for s in SENSORS:
            out |= self.flags[s]
        return out

    def wrench_above(self, max_force_n: float, max_torque_nm: float) -> str:
        """"" or a sentence naming the first sensor whose |force| (N) or |torque| (N·m) is above the
        bound (``safety.max_wrench_force`` / ``safety.max_wrench_torque``)."""
        for s in SENSORS:
            fx, fy, fz, tx, ty, tz = self.wrench[s].tolist()  # Python floats: 10x cheaper than numpy scalars
            f = math.sqrt(fx * fx + fy * fy + fz * fz)
            t = math.sqrt(tx * tx + ty * ty + tz * tz)
            if not f <= max_force_n:  # NaN-safe
                return f"{s} sensor: |force| {f:.1f} N above safety.max_wrench_force = {max_force_n:g} N"
            if not t <= max_torque_nm:
                return f"{s} sensor: |torque| {t:.2f} N·m above safety.max_wrench_torque = {max_torque_nm:g} N·m"
        return ""


@message
class TorqueEstimate(Message):
    """Estimated human-applied joint torques Γ̂ (N·m), per-sensor contributions and comfort (eq. 6)."""

    scheme: str = wire(Str(SCHEMES), "", "estimation scheme")
    gamma: np.ndarray = wire(VEC7, "N·m", "estimated human-applied joint torques Γ̂")
    contrib: dict[str, np.ndarray] = wire(PerSensor(VEC7), "N·m", "per-sensor joint torque contributions (J_s^T F_s)_j")
    comfort: np.ndarray = wire(VEC7, "1", "comfort level cl_j = 1 - |τ_j| / τ_j,max (eq. 6)",
                               default=lambda: np.ones(N_JOINTS))


@message
class JointReference(Message):
    """Joint reference for the drives: ``q_ref`` (rad), ``dq_ref`` (rad/s), ``limited`` per joint."""

    scheme: str = wire(Str(SCHEMES), "", "admittance scheme")
    mode: str = wire(Str(MODES), "", "admittance, mirror, or hold (q_ref frozen)", default="hold")
    q_ref: np.ndarray = wire(VEC7, "rad", "joint position reference")
    dq_ref: np.ndarray = wire(VEC7, "rad/s", "joint velocity reference")
    limited: np.ndarray = wire(BOOL7, "", "a limit clipped this joint's reference")


@message
class MirrorTarget(Message):
    """The leader's measured joint state mapped into the follower's joint space (rad, rad/s).
    ``arm`` is the follower, ``source_arm`` the leader."""

    source_arm: str = wire(ARM, "", "the leader arm", default="left")
    q: np.ndarray = wire(VEC7, "rad", "leader posture mapped into the follower's joint space")
    dq: np.ndarray = wire(VEC7, "rad/s", "leader velocity mapped into the follower's joint space")
    clipped: np.ndarray = wire(BOOL7, "", "the target was clipped into the follower's joint range")


@message
class Status(Message):
    """Health of one service: ``state`` ok|hold|fault, a machine ``code``, a human ``detail`` and
    ``counters`` (rejected, stale, ...)."""

    arm: str = wire(ARM_OR_BOTH, "", "the arm this status is about, or both", required=True)
    service: str = wire(TEXT, "", "service name")
    state: str = wire(Str(STATES), "", "ok, hold or fault")
    code: str = wire(TEXT, "", "machine-readable reason of the state")
    detail: str = wire(TEXT, "", "human-readable detail")
    counters: dict[str, int] = wire(Counters(), "", "event counters (rejected, stale, ...)")


@message
class Cue(Message):
    """A protocol cue of the trial runner (Algorithm 1). ``position`` is the target tip position (m,
    base frame of ``arm``)."""

    arm: str = wire(ARM_OR_BOTH, "", "the arm cued, or both", required=True)
    trial: str = wire(TEXT, "", "trial id")
    scheme: str = wire(Str(SCHEMES), "", "scheme of the block")
    phase: str = wire(Str(PHASES), "", "protocol phase", default="rest")
    target: int = wire(COUNT, "", "cued target index")
    from_target: int = wire(COUNT, "", "target the move starts from")
    duration_s: float = wire(Float(), "s", "cued duration")
    position: np.ndarray = wire(Vec(3), "m", "target tip position in the arm's base frame")
    subject: str = wire(TEXT, "", "simulated subject")


@message
class EStop(Message):
    """Operator e-stop: ``engaged=True`` latches hold on ``arm`` ("both" for all arms);
    ``engaged=False`` is the explicit re-arm that releases it."""

    arm: str = wire(ARM_OR_BOTH, "", "the arm stopped, or both", required=True)
    engaged: bool = wire(Bool(), "", "true latches hold; false is the explicit re-arm", default=True)
    source: str = wire(TEXT, "", "who sent it")
    reason: str = wire(TEXT, "", "why")


@message
class GroundTruth(Message):
    """Simulation only: what the simulated person really applied at this sample (same ``seq`` and
    ``t_ns`` as the SensorSample), for measuring estimators. Published by the sim backend on its own
    key; never read by the controller."""

    gamma: np.ndarray = wire(VEC7, "N·m", "true human-applied joint torques Σ_s J_s^T F_s (noise-free wrenches)")
    wrench: dict[str, np.ndarray] = wire(PerSensor(Vec(6)), "N, N·m", "noise-free cuff wrench per sensor, "
                                         "[fx fy fz tx ty tz] in its frame")


# --------------------------------------------------------------------------- JSON Schema
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_PREFIX = "exo_ul8."


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of the JSON form of ``cls`` (:meth:`Message.to_dict`), from its
    field declarations: every field with its kind's schema, unit and meaning."""
    props: dict[str, Any] = {"v": {"type": "integer", "description": "wire version of the contract"}}
    required = ["v"]
    for name, spec in specs(cls).items():
        p = spec.kind.schema()
        p["description"] = f"{spec.doc} ({spec.unit})" if spec.unit else spec.doc
        props[name] = p
        if not spec.optional:
            required.append(name)
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": f"{SCHEMA_PREFIX}{cls.__name__}",
        "description": (cls.__doc__ or cls.__name__).strip().split("\n")[0],
        "type": "object",
        "properties": props,
        "required": required,
    }


#: message type carried by each key kind (the part of the key after ``exo/{arm}/``)
BY_KIND: dict[str, type[Message]] = {
    "sensors": SensorSample,
    "torque": TorqueEstimate,
    "reference": JointReference,
    "mirror": MirrorTarget,
    "truth": GroundTruth,
}


def message_type_for_key(key: str) -> type[Message] | None:
    """The message class a key carries, or None for keys outside the data contract."""
    from exo_ul8 import keys

    if key == keys.CUE:
        return Cue
    if key == keys.ESTOP:
        return EStop
    _arm_, kind = keys.parse(key)
    if kind.startswith("status/"):
        return Status
    return BY_KIND.get(kind)
