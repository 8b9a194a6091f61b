"""``exo replay --jobs 2`` (one forked process per arm) writes the same bytes as ``--jobs 1``, including
samples the decoder refuses, and gives way to ``--jobs 1`` for a sample on the other arm's topic; the
replay's imports stay lean (no report, matplotlib or rich at start-up)."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

from exo_analysis.recording import iter_raw
from exo_ul8 import keys
from exo_ul8.messages import SensorSample
from services.recorder.writer import TrialWriter
from services.replay.example import make_example_recording
from services.replay.main import replay


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    p = tmp_path_factory.mktemp("par") / "example.mcap"
    make_example_recording(p, seconds=0.6)
    return p


def _rewrite(src, dst, edit) -> None:
    """Copy ``src`` record by record to ``dst``, ``edit(i, topic, data)`` giving the payloads to write."""
    with TrialWriter(dst, transforms=False) as w:
        for i, (topic, data, log_time, pub) in enumerate(iter_raw(src)):
            for payload in edit(i, topic, data):
                w.write_sample(topic, payload, log_time, pub)


def _both(src, tmp_path, scheme="A"):
    a, b = tmp_path / "serial.mcap", tmp_path / "parallel.mcap"
    wa = replay(src, None, a, scheme=scheme, progress=False, jobs=1)
    wb = replay(src, None, b, scheme=scheme, progress=False, jobs=2)
    return a.read_bytes(), b.read_bytes(), wa, wb


def test_parallel_output_is_byte_identical_to_serial(example, tmp_path):
    a, b, wa, wb = _both(example, tmp_path, scheme="B")
    assert a == b and wa == wb and wa[keys.reference("left")] == wa[keys.reference("right")] > 50


def test_refused_samples_are_skipped_the_same_way(example, tmp_path):
    bad = tmp_path / "bad.mcap"
    # garbage on each arm's topic at different places, and a truncated payload
    _rewrite(example, bad, lambda i, topic, data: [data] + ([b"\xc1garbage"] if i in (7, 40) else [])
             + ([data[:-3]] if i == 23 and topic == keys.sensors("left") else []))
    a, b, wa, wb = _both(bad, tmp_path)
    assert a == b and wa == wb


def test_a_sample_on_the_other_arms_topic_falls_back_to_serial(example, tmp_path, caplog):
    odd = tmp_path / "odd.mcap"

    def edit(i, topic, data):
        if i == 30 and topic == keys.sensors("right"):
            s = SensorSample.decode(data)
            return [data, SensorSample(arm="left", seq=s.seq, t_ns=s.t_ns, q=s.q, dq=s.dq, wrench=s.wrench,
                                       flags=s.flags).encode()]
        return [data]

    _rewrite(example, odd, edit)
    with caplog.at_level(logging.WARNING, logger="services.replay.main"):
        a, b, wa, wb = _both(odd, tmp_path)
    assert a == b and wa == wb
    assert "says arm 'left': running both arms in one process" in caplog.text


def test_replay_start_up_imports_no_report_matplotlib_or_rich():
    code = ("import sys, exo_runtime.cli, services.replay.main; "
            "print(sorted(m for m in ('matplotlib', 'exo_analysis.report', 'rich', 'scipy', 'filterpy') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "[]", r.stdout
