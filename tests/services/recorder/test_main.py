from services.recorder.main import output_path


def test_output_path_never_overwrites(tmp_path):
    f = tmp_path / "a.mcap"
    assert output_path(str(f)) == f
    f.write_bytes(b"x")
    p2 = output_path(str(f), now=0)
    assert p2.parent == tmp_path and p2.name == "session-19700101T000000Z.mcap"
    p2.write_bytes(b"y")
    p3 = output_path(str(tmp_path), now=0)
    assert p3.name == "session-19700101T000000Z-1.mcap"


import argparse  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from exo_runtime.host import Host  # noqa: E402
from exo_ul8 import keys  # noqa: E402
from exo_ul8.config import load_config  # noqa: E402
from services.recorder.component import RecorderComponent  # noqa: E402


@pytest.mark.parametrize("rx", ["ring", "callback"])
def test_the_recorder_component_stores_every_sample_verbatim_off_the_callback(tmp_path, session_factory, rx):
    """Real Zenoh sessions: what a publisher puts is in the file, byte for byte, in order per channel, with
    publish time = log time, monotonic per channel; alive tokens are not recorded."""
    pub_s = session_factory()
    host = Host(session_factory())
    path = tmp_path / "rec.mcap"
    try:
        rec = host.add(RecorderComponent, load_config(None), ["right", "left"],
                       argparse.Namespace(out=str(path), config=None, meta=None, rx=rx, view=False))
        host.ready()
        host.start()
        topics = (keys.sensors("right"), keys.torque("left"), "exo/right/new_key")
        pubs = {k: pub_s.declare_publisher(k) for k in topics}
        deadline = time.monotonic() + 30
        while not all(p.matching_status.matching for p in pubs.values()):  # routed before the first put
            assert time.monotonic() < deadline
            time.sleep(0.01)
        sent = {k: [f"{k}:{i}".encode() + bytes(i % 7) for i in range(300)] for k in pubs}
        for i in range(300):
            for k, p in pubs.items():
                p.put(sent[k][i])
        deadline = time.monotonic() + 30
        counters = host.components["recorder"].counters
        while rec._others < 900:  # bounded wait: writer caught up
            assert time.monotonic() < deadline, dict(counters)
            time.sleep(0.01)
    finally:
        host.close()
    got: dict[str, list] = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=False):
            got.setdefault(ch.topic, []).append((bytes(m.data), m.log_time, m.publish_time, m.sequence))
    own = {keys.status(a, "recorder") for a in ("right", "left")}
    assert set(got) - own == set(sent)
    for k in sent:
        msgs = got[k]
        assert [m[0] for m in msgs] == sent[k]
        assert [m[3] for m in msgs] == list(range(300))
        assert all(m[1] == m[2] for m in msgs)
        assert all(a[1] <= b[1] for a, b in zip(msgs, msgs[1:], strict=False))


def test_a_recording_of_nothing_but_its_own_status_is_removed(tmp_path, session_factory):
    host = Host(session_factory())
    path = tmp_path / "rec.mcap"
    try:
        host.add(RecorderComponent, load_config(None), ["right", "left"],
                 argparse.Namespace(out=str(path), config=None, meta=None, rx="callback", view=False))
        host.ready()
        host.start()
    finally:
        host.close()
    assert not path.exists()


def test_a_ring_recorder_hosted_with_publishers_refuses_to_start(tmp_path, session_factory):
    """The ring is a Zenoh subscriber of the host's session, which never gets the publications of the
    components hosted with it: such a recording would miss them, so it refuses (callback mode gets them)."""
    from exo_ul8.errors import RecordingError

    host = Host(session_factory())
    try:
        with pytest.raises(RecordingError, match="rx ring"):
            host.add(RecorderComponent, load_config(None), ["right"],
                     argparse.Namespace(out=str(tmp_path / "r.mcap"), config=None, meta=None, rx="ring", view=False,
                                        hosted=("sensor_io", "estimator", "reference", "recorder")))
    finally:
        host.close()
    assert not (tmp_path / "r.mcap").exists()
