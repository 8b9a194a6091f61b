"""The v2 encoder's fast paths (exo_ul8.messages._compile_encoder, made cheaper for replay's ~60,000
encodes per 30,000 samples) give the generic encoder's dict and bytes for values of every type a caller
may hand it: float64 arrays, views, other dtypes, lists, numpy scalars, bool arrays and int lists.
(Here rather than in tests/exo_ul8 because replay's branch may only add tests under its own folder.)"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from exo_ul8 import SENSORS
from exo_ul8.messages import CODECS, JointReference, SensorSample, TorqueEstimate


def _vectors(rng: np.random.Generator, n: int) -> list:
    base = rng.normal(size=2 * n)
    return [base[:n].copy(), base[::2], base[:n].astype(np.float32), base[:n].tolist(),
            base[:n].astype(">f8"), np.arange(n), base[:n].reshape(1, n)[0]]


@pytest.mark.parametrize("k", range(7))
def test_fast_encoder_gives_the_generic_dict_and_bytes(k):
    rng = np.random.default_rng(k)
    c = CODECS[2]
    vec7, vec6 = _vectors(rng, 7)[k], _vectors(rng, 6)[k]
    seqs = [5, np.int64(5), True, 2**40]
    bools = [np.zeros(7, bool), np.array([1, 0, 1, 0, 1, 0, 1]), [True] * 7, np.ones(14, bool)[::2]]
    msgs = [
        TorqueEstimate(arm="left", seq=seqs[k % 4], t_ns=123, run=k % 2, scheme="B", gamma=vec7,
                       contrib={s: vec7 for s in SENSORS}, comfort=vec7),
        JointReference(arm="right", seq=seqs[k % 4], t_ns=np.uint64(9), scheme="A", mode="hold", q_ref=vec7,
                       dq_ref=vec7, limited=bools[k % 4]),
        SensorSample(arm="right", seq=1, t_ns=2, run=np.int32(3), q=vec7, dq=vec7, wrench={s: vec6 for s in SENSORS},
                     flags={s: [0, np.int64(2), True][i] for i, s in enumerate(SENSORS)}),
    ]
    for m in msgs:
        fast, generic = c.to_dict(m), c._to_dict(m)
        assert list(fast) == list(generic)
        for key, want in generic.items():
            got = fast[key]
            assert type(got) is type(want) and got == want, (type(m).__name__, key)
            if isinstance(want, list):
                assert [type(x) for x in got] == [type(x) for x in want], (type(m).__name__, key)
        try:
            want_b = msgpack.packb(generic, use_bin_type=True)
        except TypeError:  # a numpy scalar msgpack cannot pack: both refuse it
            with pytest.raises(TypeError):
                msgpack.packb(fast, use_bin_type=True)
        else:
            assert msgpack.packb(fast, use_bin_type=True) == want_b, type(m).__name__
