"""Real-time options: validated by the config SPEC, applied where permitted, skipped (logged) where not."""

from __future__ import annotations

import logging
import os
import sys
import threading

import pytest

from exo_runtime import realtime
from exo_ul8.config import load_config, parse_config
from exo_ul8.errors import ConfigError


def cfg(**rt):
    return parse_config({"realtime": rt}).arm("right") if rt else load_config(None).arm("right")


def test_defaults_change_nothing(monkeypatch):
    called = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda *a: called.append(a))
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: called.append(a))
    monkeypatch.setattr(os, "setpriority", lambda *a: called.append(a))
    assert realtime.apply(cfg(), "estimator") == {}
    assert called == []


@pytest.mark.parametrize("data,needle", [
    ({"policy": "rr"}, "realtime.policy"),
    ({"priority": 99}, "realtime.priority"),
    ({"priority": 0}, "realtime.priority"),
    ({"nice": -21}, "realtime.nice"),
    ({"cpus": "0,a"}, "realtime.cpus"),
    ({"cpus": "1-"}, "realtime.cpus"),
    ({"cpus": 1}, "realtime.cpus"),
    ({"lock_memory": 1}, "realtime.lock_memory"),
    ({"spin_us": -1.0}, "realtime.spin_us"),
])
def test_bad_values_are_refused_naming_the_key(data, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        parse_config({"realtime": data})


def test_affinity_is_applied_to_the_cpus_this_process_may_use():
    mine = os.sched_getaffinity(0)
    spec = ",".join(str(c) for c in sorted(mine))
    try:
        assert realtime.apply(cfg(cpus=spec), "estimator") == {"cpus": "applied"}
        assert os.sched_getaffinity(0) == mine
    finally:
        os.sched_setaffinity(0, mine)


def test_fifo_without_permission_is_skipped_with_one_log_line(monkeypatch, caplog):
    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING, logger="exo_runtime.realtime"):
        res = realtime.apply(cfg(policy="fifo", priority=80), "sensor_io")
    assert res["policy"].startswith("skipped") and "CAP_SYS_NICE" in res["policy"]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "realtime.policy" in warnings[0].getMessage()


def test_fifo_where_permitted_asks_for_the_configured_priority(monkeypatch):
    got = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, param: got.append((pid, pol, param.sched_priority)))
    assert realtime.apply(cfg(policy="fifo", priority=70), "reference") == {"policy": "applied"}
    assert got == [(0, os.SCHED_FIFO, 70)]


def test_negative_nice_without_permission_is_skipped(monkeypatch):
    def refuse(*_a):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "setpriority", refuse)
    assert realtime.apply(cfg(nice=-5), "recorder")["nice"].startswith("skipped")


def test_memory_lock_with_a_small_limit_is_skipped_not_attempted(monkeypatch):
    import resource

    monkeypatch.setattr(resource, "getrlimit", lambda _r: (65536, 65536))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    monkeypatch.setattr(realtime, "_mlockall", lambda: pytest.fail("mlockall must not be tried"))
    assert "memlock limit" in realtime.apply(cfg(lock_memory=True), "sensor_io")["lock_memory"]


def test_env_override_is_parsed_and_validated():
    c = realtime.effective(cfg(), "policy=fifo,priority=80,cpus=0,2-3 lock_memory=true")
    assert (c["realtime.policy"], c["realtime.priority"], c["realtime.cpus"], c["realtime.lock_memory"]) == (
        "fifo", 80, "0,2-3", True)
    assert realtime.effective(cfg(), "") is not None
    with pytest.raises(ConfigError, match="EXO_REALTIME.*realtime.priority"):
        realtime.effective(cfg(), "priority=200")
    with pytest.raises(ConfigError, match="EXO_REALTIME"):
        realtime.effective(cfg(), "fast please")
    with pytest.raises(ConfigError, match="realtime.policy"):
        realtime.effective(cfg(), "policy=rr")


def test_parse_cpus():
    assert realtime.parse_cpus("0,2-3,5") == {0, 2, 3, 5}
    assert realtime.parse_cpus("1") == {1}


def test_switch_interval_is_set_in_this_interpreter_and_refused_out_of_range():
    before = sys.getswitchinterval()
    try:
        assert realtime.apply(cfg(switch_interval_us=200.0), "sensor_io") == {"switch_interval_us": "applied"}
        assert round(sys.getswitchinterval() * 1e6) == 200
        assert realtime.apply(cfg(switch_interval_us=200.0), "sensor_io") == {}  # already so: nothing to apply
    finally:
        sys.setswitchinterval(before)
    for bad in (10.0, 2e5):
        with pytest.raises(ConfigError, match=r"realtime\.switch_interval_us"):
            parse_config({"realtime": {"switch_interval_us": bad}})


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities are Linux only")
def test_a_background_thread_runs_nicer_than_its_process_and_the_rest_of_the_process_is_unchanged():
    main_tid = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, main_tid)
    seen: dict[str, object] = {}

    def body() -> None:
        tid = threading.get_native_id()
        seen["result"] = realtime.demote_this_thread("test-writer")
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, tid)
        seen["policy"] = os.sched_getscheduler(tid)

    t = threading.Thread(target=body)
    t.start()
    t.join(timeout=10)
    assert seen["nice"] == min(19, before + realtime.BACKGROUND_NICE_STEP)
    assert seen["result"] == f"nice {seen['nice']}"
    assert seen["policy"] == os.SCHED_OTHER
    assert os.getpriority(os.PRIO_PROCESS, main_tid) == before  # only that thread


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities are Linux only")
def test_a_background_thread_of_a_fifo_process_drops_to_sched_other():
    seen: dict[str, object] = {}

    def body() -> None:
        tid = threading.get_native_id()
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(10))  # as realtime.policy = "fifo" leaves it
        except PermissionError:
            seen["skip"] = True
            return
        seen["result"] = realtime.demote_this_thread("test-writer")
        seen["policy"] = os.sched_getscheduler(tid)

    t = threading.Thread(target=body)
    t.start()
    t.join(timeout=10)
    if seen.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    assert seen["policy"] == os.SCHED_OTHER and str(seen["result"]).startswith("nice ")
