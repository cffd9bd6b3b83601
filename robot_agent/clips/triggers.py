"""The triggers the robot fires by itself, beside the ones a person or the loop gives
(intervention, help request, e-stop, capture): the model unsure for a while, and a candidate
model failing its shadow check (docs/robot.md, "Clips").

- ``HighSigmaWatch``: a perception result is *unsure* when its σ exceeds safety's "the model
  says it does not know" limits (``robot_agent.safety``: σ_φ > 8°, σ_d > 0.12, the limits
  that count a result unhealthy). Safety asks a person for help when 80 % of 2 s of results
  are unhealthy; the watch fires earlier, at half of 1 s, so the clip holds the stretch in
  which the model began to doubt — including the times it recovered on its own, which no
  help request would show — and at most once a minute, so a long bad stretch fills the disk
  with one clip a minute, not one per frame.
- ``ShadowFailWatch``: the shadow check (``robot_agent.shadow.ShadowJudge``) judges a
  candidate over its whole window, and the updater drops the judge from ``LiveModels.shadow``
  once it has a verdict. The watch keeps the judge it last saw; when it leaves the slot with
  a "fail" verdict, the watch fires with the judge's reason. It reads the verdict only of a
  judge already gone (already decided, never fed again), so it never changes when the
  updater's verdict is taken. A per-frame disagreement (this frame's |Δφ| between the two
  models) is not public in ``LiveModels``; this trigger is the verdict's, at most once per
  candidate, and holds the last 10 s of the window it failed on.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from robot_agent.safety import MAX_SIGMA_HEADING_DEG, MAX_SIGMA_RATIO, MIN_HEALTH_RESULTS

HIGH_SIGMA_HEADING_DEG = MAX_SIGMA_HEADING_DEG  # [°] unsure above this (safety's limit, 8°)
HIGH_SIGMA_RATIO = MAX_SIGMA_RATIO  # [1] ... or σ_d above this (safety's limit, 0.12)
HIGH_SIGMA_WINDOW_S = 1.0  # [s] judged over this window (half of safety's 2 s)
HIGH_SIGMA_SHARE = 0.5  # [1] fires when this share of the window's results are unsure
HIGH_SIGMA_MIN_RESULTS = MIN_HEALTH_RESULTS  # [results] at least these in the window (5)
HIGH_SIGMA_COOLDOWN_S = 60.0  # [s] at most one high-σ clip this often (36 m at 0.6 m/s)


class HighSigmaWatch:
    """``observe(stamp_s, σ_φ, σ_d)`` per perception result; True when it fires."""

    def __init__(
        self,
        sigma_heading_deg: float = HIGH_SIGMA_HEADING_DEG,
        sigma_ratio: float = HIGH_SIGMA_RATIO,
        window_s: float = HIGH_SIGMA_WINDOW_S,
        share: float = HIGH_SIGMA_SHARE,
        min_results: int = HIGH_SIGMA_MIN_RESULTS,
        cooldown_s: float = HIGH_SIGMA_COOLDOWN_S,
    ) -> None:
        if not (sigma_heading_deg > 0 and sigma_ratio > 0 and window_s > 0 and 0 < share <= 1):
            raise ValueError("σ limits and window must be > 0 and share in (0, 1]")
        self.sigma_heading_deg, self.sigma_ratio = sigma_heading_deg, sigma_ratio
        self.window_s, self.share, self.min_results = window_s, share, max(1, min_results)
        self.cooldown_s = cooldown_s
        self._window: deque[tuple[float, bool]] = deque()
        self._fired_s = -math.inf

    def reset(self) -> None:
        self._window.clear()
        self._fired_s = -math.inf

    def unsure(self, sigma_heading_deg: float | None, sigma_ratio: float | None) -> bool | None:
        """Whether one result is unsure; None for a model without σ heads (not counted). A
        σ that is not a number counts as unsure: the model gave nothing to trust."""
        if sigma_heading_deg is None and sigma_ratio is None:
            return None
        for sigma, limit in (
            (sigma_heading_deg, self.sigma_heading_deg),
            (sigma_ratio, self.sigma_ratio),
        ):
            if sigma is not None and (not math.isfinite(sigma) or sigma > limit):
                return True
        return False

    def observe(
        self, stamp_s: float, sigma_heading_deg: float | None, sigma_ratio: float | None
    ) -> bool:
        unsure = self.unsure(sigma_heading_deg, sigma_ratio)
        if unsure is None:
            return False
        self._window.append((stamp_s, unsure))
        while self._window and self._window[0][0] < stamp_s - self.window_s:
            self._window.popleft()
        n = len(self._window)
        if n < self.min_results or stamp_s - self._fired_s < self.cooldown_s:
            return False
        if sum(u for _, u in self._window) / n >= self.share:
            self._fired_s = stamp_s
            return True
        return False


class ShadowFailWatch:
    """``observe(live_models)`` once per tick; the failed judge's reason when one has left
    the shadow slot with a "fail" verdict, else None (module docstring)."""

    def __init__(self) -> None:
        self._judge: Any = None

    def observe(self, live_models: Any) -> str | None:
        shadow = live_models.shadow  # (Perception, ShadowJudge) | None; replaced, never mutated
        judge = None if shadow is None else shadow[1]
        gone, self._judge = self._judge, judge
        if gone is None or gone is judge:
            return None
        verdict = gone.verdict()
        return str(verdict.reason) if verdict.state == "fail" else None
