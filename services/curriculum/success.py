"""p_s of Section IV.C: the test success rate that sets epsilon = alpha exp(-2 p_s), over a window of test episodes."""

from __future__ import annotations

import math
from collections import deque
from typing import Any


class TestSuccessWindow:
    """The success rate over the latest `episodes` test episodes, from test results that each cover several.

    Why a window. The paper measures p_s on 160 test episodes per epoch; a run that tests on 10 episodes per epoch
    would otherwise set epsilon from 10 coin flips: at p_s = 0.5 their standard error is 0.16, which moves
    epsilon = alpha exp(-2 p_s) by a factor of exp(+-0.32), between 0.73x and 1.38x, from one epoch to the next on
    noise alone. Over 160 episodes the standard error is at most 0.04 (a factor between 0.92x and 1.08x). The
    window counts episodes, not results, so a run that tests on 160 episodes an epoch (the paper's) gets exactly
    the latest epoch's rate, and one that tests on 10 gets the latest 16 epochs'. The price is lag: p_s trails a
    rising success curve by half a window, and so epsilon stays a little higher for a little longer.

    Each result stands for `episodes` test episodes with `success_rate` of them successful. The window is the
    newest results whose episodes add up to `episodes`; the oldest of them counts only with the episodes that fall
    inside the window, as if its successes were spread evenly over its episodes. Before any result, p_s is 0 (the
    agent is taken to fail every task goal, so epsilon = alpha); until `episodes` test episodes have been seen, p_s
    is the rate over all of them.

    State is plain data (`state_dict`): a list of [success_rate, episodes] pairs, oldest first.
    """

    __test__ = False  # not a pytest test class despite its name

    def __init__(self, episodes: int) -> None:
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"the test-success window needs an integer number of episodes >= 1, got {episodes!r}")
        self.episodes = episodes
        self._results: deque[tuple[float, int]] = deque()
        self._held = 0  # episodes of the results held, the oldest one whole

    def add(self, success_rate: float, episodes: int) -> None:
        """Take in one test result: `episodes` >= 1 test episodes of which the fraction `success_rate` succeeded."""
        if not (math.isfinite(success_rate) and 0.0 <= success_rate <= 1.0):
            raise ValueError(f"test success rate must lie in [0, 1], got {success_rate}")
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"a test result needs an integer number of episodes >= 1, got {episodes!r}")
        self._results.append((float(success_rate), episodes))
        self._held += episodes
        # Drop the oldest result while the newer ones alone fill the window.
        while self._held - self._results[0][1] >= self.episodes:
            self._held -= self._results.popleft()[1]

    def success_rate(self) -> float:
        """p_s over the latest `episodes` test episodes (all of them while fewer were seen; 0 before any)."""
        if not self._results:
            return 0.0
        surplus = max(0, self._held - self.episodes)  # episodes of the oldest result that fall outside the window
        successes, counted = 0.0, 0
        for index, (rate, episodes) in enumerate(self._results):
            weight = episodes - surplus if index == 0 else episodes
            successes += rate * weight
            counted += weight
        return min(1.0, max(0.0, successes / counted))

    def __len__(self) -> int:
        """Test episodes inside the window."""
        return min(self._held, self.episodes)

    def state_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "results": [[rate, episodes] for rate, episodes in self._results]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["episodes"]) != self.episodes:
            raise ValueError(
                f"test-success window checkpoint spans {state['episodes']} episodes; this one {self.episodes}: "
                "resume with the checkpoint's curriculum.test_success_window"
            )
        self._results.clear()
        self._held = 0
        for rate, episodes in state["results"]:
            self.add(float(rate), int(episodes))
