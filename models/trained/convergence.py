"""Whether a training converged, by one rule fixed in code, so that no score is quoted from a model stopped while
its validation curve was still rising.

The rule: the monitored validation metric (higher is better: wIoU / mIoU in 0-1) gained less than
:data:`MAX_FINAL_GAIN` over the last third of the run: the best value among the validations after two thirds of the
steps run exceeds the best of the middle third by less than that. The middle third, not everything before: an early
lucky validation (a glasshouse UNet scored 64 mIoU at step 40, fell to 41 and was still climbing past 60 at step 720)
would otherwise hide a curve that is still rising. A run needs :data:`MIN_VALIDATIONS` validations, at least two
of them in its last third, to be judged at all (fewer cannot tell a plateau from noise); a falling curve counts as
converged (the best checkpoint, kept by the trainer, is the one scored). Early stopping is judged by the same rule on
the steps that ran. Every training records the verdict and the curve it read in model.json (``convergence``);
evaluate marks each table row and claims decides nothing from trainings that did not converge.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

#: Largest gain (in the metric's 0-1 units: 0.01 = 1 IoU point) over the last third that still counts as flat.
MAX_FINAL_GAIN = 0.01
#: Validations a run needs before it can be judged, and how many of them must fall in its last third.
MIN_VALIDATIONS = 4
MIN_FINAL_VALIDATIONS = 2
RULE = (
    f"converged: the monitored validation metric gained < {100 * MAX_FINAL_GAIN:.0f} point over the last third of "
    f"the steps run (best after 2/3 minus best between 1/3 and 2/3; >= {MIN_VALIDATIONS} validations, "
    f">= {MIN_FINAL_VALIDATIONS} "
    "in the last third)"
)


@dataclass(frozen=True)
class Convergence:
    """The verdict on one training and what it was read from."""

    converged: bool
    reason: str
    monitor: str
    final_gain: float | None  # best in the last third minus best in the middle third (None: not judged)
    steps: list[int]
    values: list[float]
    rule: str = RULE

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def assess(history: Iterable[Mapping[str, Any]], monitor: str) -> Convergence:
    """The verdict on a training from its validation history (``{"step", "metrics": {monitor: value}}`` entries)."""
    points = sorted(
        (int(entry["step"]), float(entry["metrics"][monitor]))
        for entry in history
        if monitor in entry.get("metrics", {}) and not math.isnan(float(entry["metrics"][monitor]))
    )
    steps, values = [s for s, _ in points], [v for _, v in points]
    if len(points) < MIN_VALIDATIONS:
        return Convergence(
            False, f"{len(points)} validation(s): too few to tell a plateau", monitor, None, steps, values
        )
    first_third, split = steps[-1] / 3, steps[-1] * 2 / 3
    before = [v for s, v in points if first_third < s <= split]
    after = [v for s, v in points if s > split]
    if len(after) < MIN_FINAL_VALIDATIONS or not before:
        return Convergence(
            False,
            f"{len(after)} validation(s) in the last third of the run, {len(before)} in the middle third: too few to "
            "tell a plateau",
            monitor,
            None,
            steps,
            values,
        )
    gain = max(after) - max(before)
    if gain < MAX_FINAL_GAIN:
        reason = f"{monitor} gained {100 * gain:+.1f} points over the last third (under {100 * MAX_FINAL_GAIN:.0f})"
        return Convergence(True, reason, monitor, gain, steps, values)
    reason = f"{monitor} still rising: {100 * gain:+.1f} points over the last third"
    return Convergence(False, reason, monitor, gain, steps, values)


def recorded(meta: Mapping[str, Any]) -> Convergence | None:
    """The verdict model.json records (None for trainings made before the rule existed)."""
    data = meta.get("convergence")
    if not isinstance(data, Mapping):
        return None
    return Convergence(
        converged=bool(data["converged"]),
        reason=str(data["reason"]),
        monitor=str(data["monitor"]),
        final_gain=None if data.get("final_gain") is None else float(data["final_gain"]),
        steps=[int(s) for s in data.get("steps", [])],
        values=[float(v) for v in data.get("values", [])],
        rule=str(data.get("rule", RULE)),
    )
