"""Both layouts as processes (the launcher's ``separate``, ``composed`` and ``composed-per-arm``: the
estimator and reference of both arms as separate services, in one ``exo run estimator reference``
process, or in one such process per arm), fed the same closed-loop simulated trial of both arms by a
test session playing sensor_io: the torques and references every other process sees on Zenoh are
bit-identical across the layouts (payload bytes, seq by seq)."""

from __future__ import annotations

import pytest
import zenoh

from exo_runtime.launcher import IO_LAYOUTS, LAYOUTS, LocalStack, default_services
from exo_runtime.session import zenoh_config
from exo_ul8 import keys
from exo_ul8.config import load_config
from tests.exo_runtime.layout_driver import ARM_AT, SimDriver, assert_bit_identical

pytestmark = pytest.mark.slow

CONFIG = "deploy/config/default.toml"
ARMS = ["right", "left"]
CYCLES = 500
#: runs per layout until one armed on ARM_AT and stayed armed (bounded); 4 were all late twice in CI
#: in the full suite (a slow phase of the machine outlasting them)
ATTEMPTS = 8


def _run(tmp_path, layout: str, attempt: int = 0) -> tuple[dict, dict, list[str]]:
    dep = load_config(CONFIG)
    with LocalStack(tmp_path / f"{layout}-{attempt}") as st:
        names = []
        for name, module, args in default_services(CONFIG, "both", 0.0, None, layout=layout):
            if name != "sensor_io":  # the test plays sensor_io
                st.spawn(name, module, args)
                names.append(name)
        # a client: its re-arm and samples reach the services over one link (the router's), in order
        s = zenoh.open(zenoh_config(mode="client", connect=[st.endpoint]))
        driver = SimDriver(s, ARMS, dep)
        try:
            driver.wait_alive()
            modes = driver.run(CYCLES)
            assert st.check_alive() == []
            return driver.payloads, modes, names
        finally:
            driver.close()
            s.close()


def _armed_at_and_stayed(modes: list[str], arm_at: int) -> bool:
    """The reference held until cycle ``arm_at`` and was in admittance from then on."""
    return all(m == "hold" for m in modes[:arm_at]) and all(m == "admittance" for m in modes[arm_at:])


def _first_difference(a: dict[str, list[str]], b: dict[str, list[str]]) -> dict[str, str]:
    """Per arm: the first cycle whose modes differ and the modes around it (for a failure message)."""
    out = {}
    for arm in a:
        k = next((i for i, (x, y) in enumerate(zip(a[arm], b[arm], strict=False)) if x != y), None)
        if k is not None:
            out[arm] = f"cycle {k}: {a[arm][max(0, k - 2):k + 3]} vs {b[arm][max(0, k - 2):k + 3]}"
    return out


def test_every_layout_gives_bit_identical_torques_and_references(tmp_path):
    assert LAYOUTS == ("separate", "composed", "composed-per-arm", *IO_LAYOUTS)  # IO layouts: test_io_layout.py
    # Two timing events are not the computation: the re-arm (an EStop on its own key) races the samples
    # through the router, and under load it has been seen to land a few cycles late, in any layout (the
    # base's included); and a process stalled past the reference's input timeout latches hold, as it
    # must (seen once in CI under load: a layout's modes went to hold mid-run). So every layout runs
    # until it armed on the driver's cycle ARM_AT and stayed armed (bounded); any other difference fails.
    runs, attempts = {}, {}
    for layout in ("separate", "composed", "composed-per-arm"):  # the layouts whose sensor_io the test can play
        for attempt in range(ATTEMPTS):
            runs[layout] = _run(tmp_path, layout, attempt)
            attempts[layout] = attempt + 1
            if all(_armed_at_and_stayed(m, ARM_AT) for m in runs[layout][1].values()):
                break
    assert runs["separate"][2] == ["estimator", "reference"]
    assert runs["composed"][2] == ["control"]
    assert runs["composed-per-arm"][2] == ["control-right", "control-left"]
    base, base_modes, _ = runs["separate"]
    for layout in ("composed", "composed-per-arm"):
        payloads, modes, _ = runs[layout]
        assert modes == base_modes, (layout, attempts, _first_difference(base_modes, modes))
        assert assert_bit_identical(base, payloads) == 2 * CYCLES * len(ARMS)
    for a in ARMS:
        assert base_modes[a].count("admittance") >= CYCLES - 40, a
        assert len(base[keys.reference(a)]) == CYCLES
