"""Algorithm 1 of the paper as a pure schedule: which cue comes when (simulation time).

The schedule is a list of :class:`Step`; the runner walks it against the sample clock (``t_ns`` of
the arm's sensor samples), so a trial takes the same course at any ``--speed``.
"""

from __future__ import annotations

from dataclasses import dataclass

#: the longest held sensor calibration ``exo trial --calibrate-s`` accepts (s): the paper's rest is 1 min
MAX_CALIBRATE_S = 600.0


@dataclass(frozen=True)
class ProtocolTiming:
    """Durations in seconds. The paper: familiarisation 5 min, rest 1 min, 3 s per move on a
    metronome; the headless defaults shorten familiarisation and rest (the simulated person needs
    no learning), configurable up to the paper's values."""

    #: before each block's arming: the person relaxed in the held exoskeleton, the loop open, so the
    #: sensors' own noise can be identified without the admittance feeding it back (``exo tune kalman``
    #: uses these samples for the noise when there are enough: docs/tuning.md); 0 = none
    calibrate_s: float = 5.0
    familiarize_s: float = 6.0
    rest_s: float = 2.0
    move_s: float = 3.0
    touch_timeout_s: float = 3.0  #: "if not touched then keep moving": extra time allowed per move
    touch_radius_m: float = 0.02
    settle_s: float = 0.5  #: pause at a target before the return beat


@dataclass(frozen=True)
class Step:
    phase: str  #: familiarize | reach | return | rest | done
    target: int
    from_target: int
    duration_s: float


def scheme_block(n_targets: int, timing: ProtocolTiming) -> list[Step]:
    """One scheme of Algorithm 1: familiarise, rest, then #0 -> #i -> #0 for i = 1..n."""
    if not 1 <= n_targets <= 8:
        from exo_ul8.errors import ExoError

        raise ExoError(f"--targets must be between 1 and 8, got {n_targets}")
    steps: list[Step] = []
    # familiarisation: a free tour of the corners of the matrix and back to the centre
    fam = [1, 5, 3, 7] if n_targets > 1 else [1]
    per = timing.familiarize_s / (2 * len(fam)) if fam else 0.0
    if timing.familiarize_s > 0:
        for t in fam:
            steps.append(Step("familiarize", t, 0, per))
            steps.append(Step("familiarize", 0, t, per))
    steps.append(Step("rest", 0, 0, timing.rest_s))
    for i in range(1, n_targets + 1):
        steps.append(Step("reach", i, 0, timing.move_s))
        steps.append(Step("return", 0, i, timing.move_s))
    return steps
