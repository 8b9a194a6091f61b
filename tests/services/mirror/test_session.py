"""The session's generated config, its watch of the follower's sensor_io, and the report's pure helpers."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
import zenoh

from exo_ul8 import keys
from exo_ul8.config import load_config, parse_config
from exo_ul8.errors import ExoError
from exo_ul8.messages import Status
from services.mirror.report import associate_targets, interpolate_at
from services.mirror.session import MirrorSession, mirror_config
from services.trial.api import ProtocolTiming


def test_mirror_config_puts_the_follower_in_mirror_mode_and_keeps_everything_else():
    base = parse_config({"loop": {"rate_hz": 200.0}, "mirror": {"stiffness": [30.0] * 7},
                         "right": {"mirror": {"leader": "right"}, "reference": {"pd": {"kp": [0.2] * 7}}}},
                        "base.toml")
    with pytest.raises(ExoError):  # the base itself is inconsistent for a mirror service (arms disagree)
        from services.mirror.component import resolve_leader

        resolve_leader(base)
    dep = parse_config(tomllib.loads(mirror_config(base, "left", 0.6)))
    r, left = dep.arm("right"), dep.arm("left")
    assert r["reference.mode"] == "mirror" and left["reference.mode"] == "admittance"
    assert r["mirror.leader"] == left["mirror.leader"] == "left"
    assert r["mirror.assist"] == 0.6 and r["loop.rate_hz"] == 200.0
    np.testing.assert_array_equal(r["mirror.stiffness"], [30.0] * 7)
    np.testing.assert_array_equal(r["reference.pd.kp"], [0.2] * 7)
    np.testing.assert_array_equal(left["reference.pd.kp"], base.arm("left")["reference.pd.kp"])


def test_mirror_config_of_the_default_file_round_trips(tmp_path):
    dep = load_config("deploy/config/default.toml")
    p = tmp_path / "m.toml"
    p.write_text(mirror_config(dep, "right", None))
    got = load_config(p)
    for arm in ("right", "left"):
        a, b = got.arm(arm).values, dep.arm(arm).values
        for k in a:
            if k not in ("reference.mode", "mirror.leader"):
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert got.arm("left")["reference.mode"] == "mirror"


def test_associate_targets_takes_the_newest_logged_before_and_not_sampled_after():
    t_log = np.array([10, 20, 30, 40])
    t_ns = np.array([100, 200, 300, 400])
    r_log = np.array([5, 25, 35, 45, 45])
    r_t = np.array([100, 200, 200, 400, 350])
    np.testing.assert_array_equal(associate_targets(t_log, t_ns, r_log, r_t), [-1, 1, 1, 3, 2])


def test_interpolate_at_is_linear_and_clamped():
    x = np.array([0, 10, 20])
    v = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 0.0]])
    np.testing.assert_allclose(interpolate_at(x, v, np.array([-5, 5, 15, 25])),
                               [[0.0, 1.0], [0.5, 1.0], [2.0, 0.5], [3.0, 0.0]])


def _peer() -> zenoh.Session:
    """A real Zenoh session on loopback, alone (no scouting, no router): its own puts reach its own
    subscribers."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    return zenoh.open(conf)


def test_the_session_sees_the_followers_sensor_io_refusing_what_its_reference_still_runs():
    """The follower's sensor_io guard may refuse a command (e.g. an engagement ramp step that came too
    late for its cycle) and hold the drives while the reference still reports mirror mode: the session
    watches sensor_io's own Status, fails the session on it, and leaves sensor_io's ``reference_hold``
    (it only follows the reference) and the other arm's Status alone."""
    s = _peer()
    ms = MirrorSession(s, "left", "t", ProtocolTiming())
    pub = s.declare_publisher(keys.status("right", "sensor_io"))
    try:
        def put_and_wait(st: Status) -> None:
            pub.put(st.encode())
            with ms.cond:
                assert ms.cond.wait_for(lambda: ms.io_status is not None and ms.io_status.detail == st.detail, 5.0)

        put_and_wait(Status(seq=1, t_ns=0, arm="right", service="sensor_io", state="hold", code="reference_hold",
                            detail="a"))
        ms.engaged = True
        assert ms._io_refused() is None and not ms._follower_failed()
        pub.put(Status(seq=1, t_ns=0, arm="left", service="sensor_io", state="hold", code="wrench",
                       detail="other arm").encode())
        put_and_wait(Status(seq=1, t_ns=0, arm="right", service="sensor_io", state="hold", code="reference_refused",
                            detail="j1 starts from rest at 0.2000 rad/s"))
        assert ms.io_status.arm == "right"
        assert ms._io_refused() == "reference_refused j1 starts from rest at 0.2000 rad/s"
        assert ms._follower_failed()
        assert ms.failure == "the right arm's sensor_io holds: reference_refused j1 starts from rest at 0.2000 rad/s"
        put_and_wait(Status(seq=1, t_ns=0, arm="right", service="sensor_io", state="ok", code="", detail="moving"))
        ms.failure = None
        assert ms._io_refused() is None and not ms._follower_failed()
    finally:
        pub.undeclare()
        ms.close()
        s.close()
