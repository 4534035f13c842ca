"""benchmarks/goal_coverage.py: how much of the task's goals a run's training reached, on views small enough to check
by hand."""

from __future__ import annotations

import numpy as np
import pytest

from dcrl.core.goal_scatter import GoalView, save_goal_view

from .harness import import_script

goal_coverage = import_script("benchmarks", "goal_coverage")


def view(achieved, desired, below=(), env_steps: int = 20_000, env_id: str = "FetchPush-v4") -> GoalView:
    def goals(rows) -> np.ndarray:
        return np.asarray(rows, dtype=np.float32).reshape(-1, 3)

    return GoalView(
        epoch=max(env_steps // 20_000, 1),
        env_steps=env_steps,
        strategy="dcrl",
        env_id=env_id,
        achieved_goals=goals(achieved),
        below_table_goals=goals(below),
        desired_goals=goals(desired),
        exploration_goals=goals(()),
        table=(1.0, 1.6, 0.4, 1.1),
        table_height=0.4,
        desired_region=(1.1, 1.5, 0.5, 1.0),
    )


def test_coverage_counts_the_desired_goals_an_achieved_goal_came_within_the_distance_of():
    desired = [[1.0, 1.0, 0.5], [2.0, 1.0, 0.5], [3.0, 1.0, 0.5], [4.0, 1.0, 0.5]]
    # 0.03 from the first, exactly 0.0625 from the second (a distance float32 holds exactly: within, inclusive),
    # 0.07 from the third, nothing near the fourth.
    achieved = [[1.03, 1.0, 0.5], [2.0, 1.0625, 0.5], [3.0, 1.0, 0.57]]
    assert goal_coverage.coverage(view(achieved, desired), 0.0625) == pytest.approx(0.5)
    assert goal_coverage.coverage(view(achieved, desired), 0.08) == pytest.approx(0.75)
    # A goal reached off the table counts as reached: where the object went, not whether it stayed up.
    assert goal_coverage.coverage(view([], desired, below=[[4.0, 1.0, 0.5]]), 0.05) == pytest.approx(0.25)
    assert goal_coverage.coverage(view([], desired), 0.05) == 0.0
    assert goal_coverage.coverage(view(achieved, []), 0.05) == 0.0


def test_coverage_agrees_with_every_distance_computed_by_hand_on_many_goals():
    rng = np.random.default_rng(0)
    desired = rng.uniform(0, 1, (50, 3))
    achieved = rng.uniform(0, 1, (2500, 3))
    gaps = np.linalg.norm(desired[:, None, :] - achieved[None, :, :].astype(np.float32), axis=-1).min(axis=1)
    expected = np.mean(gaps <= 0.05)
    assert 0.0 < expected < 1.0
    assert goal_coverage.coverage(view(achieved, desired), 0.05) == pytest.approx(expected)


def test_fallen_share_is_of_all_achieved_goals():
    one_up_three_down = view([[1.2, 0.7, 0.42]], [[1.2, 0.7, 0.42]], below=[[1.7, 0.7, 0.1]] * 3)
    assert goal_coverage.fallen_share(one_up_three_down) == pytest.approx(0.75)
    assert goal_coverage.fallen_share(view([], [[1.2, 0.7, 0.42]])) == 0.0


def curve(name: str, coverage: dict[int, float]) -> object:
    steps = tuple(sorted(coverage))
    return goal_coverage.CoverageCurve(
        name, "FetchPush-v4", steps, tuple(coverage[s] for s in steps), tuple(0.0 for _ in steps)
    )


def test_the_levels_read_the_first_epoch_at_or_above_them_and_compare_with_the_first_run():
    first = curve("dcrl", {100: 0.05, 200: 0.1, 300: 0.2, 400: 0.5})
    slower = curve("hgg", {100: 0.0, 200: 0.0, 300: 0.0, 400: 0.1, 500: 0.3, 600: 0.3})
    higher = curve("omega", {100: 0.0, 200: 0.0, 300: 0.9})
    assert first.first_reaching(0.1) == 200
    assert first.first_reaching(0.3) == 400
    assert first.first_reaching(0.9) is None
    rows = goal_coverage.level_table([first, slower, higher], levels=(0.1, 0.5, 0.9))
    assert rows[1].split()[:4] == ["dcrl", "200", "400", "-"]
    # 0.1 at 400 over 200; 0.5 never, by 600 (its last epoch) over 400: above 1.5x; 0.9 neither run reached.
    assert rows[2].split()[:4] == ["hgg", "400", "-", "-"]
    assert rows[2].endswith("0.1: 2.00x, 0.5: >1.50x")
    # 0.9 reached at 300 where the first run never got there by 400: below 0.75x.
    assert rows[3].endswith("0.1: 1.50x, 0.5: 0.75x, 0.9: <0.75x")


def test_the_command_prints_each_run_and_refuses_runs_of_two_tasks(tmp_path, capsys):
    desired = [[1.2, 0.7, 0.42], [1.3, 0.8, 0.42]]
    push, other = tmp_path / "push", tmp_path / "reach"
    save_goal_view(view([[1.2, 0.7, 0.42]], desired, env_steps=20_000), push)
    save_goal_view(view([[1.2, 0.7, 0.42], [1.3, 0.8, 0.42]], desired, env_steps=40_000), push)
    save_goal_view(view([], desired, env_steps=20_000, env_id="FetchReach-v4"), other)
    out = tmp_path / "coverage.txt"
    goal_coverage.main([str(push), "--every", "20000", "--out", str(out)])
    text = out.read_text()
    assert "push" in text and "20,000" in text and "40,000" in text
    # Its coverage: 0.5 at 20,000 env steps, 1.0 at 40,000.
    assert text.splitlines()[1].split() == ["push", "20,000", "20,000", "20,000", "40,000"]
    # --every picks the rows of the curve: those at its multiples, and the last.
    save_goal_view(view([], desired, env_steps=60_000), push)
    goal_coverage.main([str(push), "--every", "40000", "--out", str(out)])
    series = out.read_text().split("\n\n")[1].splitlines()
    assert [row.split()[0] for row in series[2:]] == ["40,000", "60,000"]
    with pytest.raises(SystemExit, match="one task"):
        goal_coverage.main([str(push), str(other)])
    with pytest.raises(SystemExit, match="no goal views"):
        goal_coverage.main([str(tmp_path / "nothing")])
