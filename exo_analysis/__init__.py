"""Analysis of trial recordings: the paper's section V metrics, tables and figures.

    from exo_analysis import load_trial, compute_report, write_report, print_tables
    trial = load_trial("trial.mcap")          # RecordingError: missing / not MCAP / no sensor samples
    md_path = write_report(trial, "report/")  # PNG figures + report.md + report.json
    print_tables(md_path)                     # rich tables (also accepts a Report)

The names are imported on first use (PEP 562): ``exo_analysis.recording``, the one recording reader
``exo replay`` and the services use, must not pull in the report and its numpy/matplotlib stack
(270 ms of every ``exo replay`` start-up before).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from exo_analysis.report import BlockResult, Report, TargetResult, compute_report, print_tables, write_report
    from exo_analysis.segments import Block, Phase, segment
    from exo_analysis.trial import CueEvent, SensorSeries, TorqueSeries, Trial, load_trial

#: public name -> the module defining it
_EXPORTS: dict[str, str] = {
    **{n: "exo_analysis.report" for n in ("BlockResult", "Report", "TargetResult", "compute_report", "print_tables",
                                          "write_report")},
    **{n: "exo_analysis.segments" for n in ("Block", "Phase", "segment")},
    **{n: "exo_analysis.trial" for n in ("CueEvent", "SensorSeries", "TorqueSeries", "Trial", "load_trial")},
}

__all__ = [
    "Block", "BlockResult", "CueEvent", "Phase", "Report", "SensorSeries", "TargetResult", "TorqueSeries", "Trial",
    "compute_report", "load_trial", "print_tables", "segment", "write_report",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'exo_analysis' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access is a plain module attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
