"""exo trial's argument checks, before any process is started: a bad value is refused with exit 2 and
one line naming the option."""

from __future__ import annotations

import pytest

from exo_runtime.cli import main as exo_main


@pytest.mark.parametrize("value", ["-1", "nan", "inf", "1e300", "601"])
def test_a_calibration_hold_outside_its_range_is_refused(value, tmp_path, capsys):
    rc = exo_main(["trial", "--calibrate-s", value, "--out", str(tmp_path), "--id", "x", "--no-view"])
    err = capsys.readouterr().err
    assert rc == 2 and "--calibrate-s" in err, err
    assert not (tmp_path / "x" / "trial.mcap").exists()

