"""``benchmarks.criteria``: issue 17's bounds read off a run's evaluation rows and episode log."""

import csv

import pytest

from benchmarks import criteria
from benchmarks.run import COLUMNS, EPISODE_COLUMNS


def write_csv(path, fieldnames, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames, restval="")
        writer.writeheader()
        writer.writerows(rows)


def write_run(folder, evaluations, episodes, stem="seed0"):
    """``evaluations``: (step, normalized, falls, phase); ``episodes``: (end step, phase)."""
    write_csv(folder / f"{stem}.csv", COLUMNS,
              [{"step": s, "normalized": v, "falls": n, "phase": p} for s, v, n, p in evaluations])  # fmt: skip
    write_csv(folder / f"{stem}_episodes.csv", EPISODE_COLUMNS,
              [{"step": s, "return": 1.0, "length": 1, "fell": 0, "phase": p} for s, p in episodes])  # fmt: skip


def test_bounds_read_the_dip_the_hand_over_and_the_fall_rates(tmp_path, capsys):
    # Phase 1 to 100k (the 100k evaluation is logged in Phase 2, no Phase-2 episode ended yet), Phase 3 from 130k.
    evaluations = [
        (0, 50.0, 0, 1),
        (50_000, 42.0, 10, 1),
        (100_000, 60.0, 20, 2),
        (110_000, 50.0, 25, 2),
        (120_000, 40.0, 30, 2),
        (130_000, 70.0, 31, 3),
    ]
    write_run(tmp_path / "hopper-medium" / "m", evaluations, [(99_000, 1), (100_500, 2), (131_000, 3)])
    run = criteria.load_runs(tmp_path)[0]
    row = criteria.read_criteria(run, criteria.read_episodes(tmp_path, run))
    assert (row["dip"], row["falls_100k"], row["phase2_start"], row["phase2_score"]) == (-8.0, 20, 100_000, 60.0)
    assert row["phase2_worst_drop"] == -20.0 and row["phase2_until"] == 120_000 and row["in_phase3"]
    assert row["phase1_falls_per_10k"] == pytest.approx(2.0) and row["phase2_falls_per_10k"] == pytest.approx(5.0)
    assert criteria.verdicts(row) == {"dip": True, "drop": False, "fall_ratio": False, "300k": None}
    assert criteria.main([str(tmp_path)]) == 0
    assert "| hopper-medium | m/seed0 | 130000 | -8.0 ok | 20 | 100000 (to 120000, then Phase 3) | 60.0 | -20.0 **no** |" in (
        capsys.readouterr().out
    )


def test_a_phase_1_that_ends_between_evaluations_is_scored_at_the_evaluation_before(tmp_path):
    evaluations = [(0, 50.0, 0, 1), (70_000, 55.0, 7, 1), (80_000, 30.0, 9, 2), (90_000, 45.0, 10, 2)]
    write_run(tmp_path / "walker2d-medium" / "m", evaluations, [(73_000, 1), (74_000, 2)])
    run = criteria.load_runs(tmp_path)[0]
    row = criteria.read_criteria(run, criteria.read_episodes(tmp_path, run))
    assert (row["phase2_start"], row["phase2_score"], row["phase2_worst_drop"]) == (70_000, 55.0, -25.0)
    assert criteria.main([str(tmp_path), "--methods", "other"]) == 2


def test_a_hand_over_replay_is_read_as_the_run_it_continues(tmp_path, capsys):
    # The source ran on past its checkpoint (its 110k row is another hand-over's): the replay's rows replace it.
    source = tmp_path / "runs" / "hopper-medium" / "m"
    write_run(source, [(0, 50.0, 0, 1), (50_000, 45.0, 10, 1), (100_000, 60.0, 20, 2), (110_000, 0.0, 90, 2)],
              [(99_000, 1), (105_000, 2)])  # fmt: skip
    replay = tmp_path / "handover" / "hopper-medium_m_seed0_from100k_anchor.csv"
    write_run(replay.parent, [(110_000, 52.0, 21, 2), (120_000, 58.0, 22, 3)], [(101_000, 2), (121_000, 3)], replay.stem)
    run, episodes = criteria.replayed_run(replay, source / "seed0.csv")
    assert list(run.steps) == [0, 50_000, 100_000, 110_000, 120_000] and list(episodes["step"]) == [99_000, 101_000, 121_000]
    row = criteria.read_criteria(run, episodes)
    assert (row["dip"], row["phase2_start"], row["phase2_score"], row["phase2_worst_drop"]) == (-5.0, 100_000, 60.0, -8.0)
    assert row["phase2_falls_per_10k"] == pytest.approx(1.0) and row["fall_ratio"] == pytest.approx(0.5)
    assert criteria.main(["--replay", str(replay), str(source / "seed0.csv")]) == 0
    assert "| hopper-medium | replay/m_seed0_from100k_anchor | 120000 | -5.0 ok |" in capsys.readouterr().out
    # Where the replay has its record, the checkpoint's step is the record's, not the last evaluation before it.
    replay.with_suffix(".json").write_text('{"from_step": 50000}')
    assert list(criteria.replayed_run(replay, source / "seed0.csv")[0].steps) == [0, 50_000, 110_000, 120_000]
    # A replay paired with another task's run is refused, naming both.
    other = tmp_path / "runs" / "walker2d-medium" / "m"
    write_run(other, [(0, 50.0, 0, 1)], [])
    assert criteria.main(["--replay", str(replay), str(other / "seed0.csv")]) == 2
    assert "is not a walker2d-medium replay" in capsys.readouterr().err
