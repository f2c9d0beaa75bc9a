"""The statistics of the ablation tables: t intervals over seeds, the paired bootstrap over episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fixtures import per_seed_results
from selfmon_ros.agent import significance
from selfmon_ros.agent.ablation_report import significance_tables


def test_seed_interval_is_the_t_interval_and_needs_two_seeds() -> None:
    assert significance.seed_interval([0.7]) is None
    interval = significance.seed_interval([0.70, 0.72, 0.74])
    # mean 0.72, sample std 0.02, t(0.975, 2) = 4.303: half-width 4.303 * 0.02 / sqrt(3) = 0.0497
    assert interval.estimate == pytest.approx(0.72)
    assert interval.high - interval.estimate == pytest.approx(4.3027 * 0.02 / np.sqrt(3), rel=1e-3)
    assert significance.seed_interval([0.5, 0.5]) == significance.Interval(0.5, 0.5, 0.5)


def test_paired_bootstrap_finds_a_real_gain_and_not_noise() -> None:
    rng = np.random.default_rng(3)
    before = rng.integers(0, 2, size=600).astype(float)
    better = np.where(rng.random(600) < 0.15, 1.0, before)  # 15% of the failures fixed, nothing broken
    gain = significance.paired_bootstrap(before, better)
    assert gain.estimate == pytest.approx(np.mean(better - before)) and gain.excludes_zero and gain.low > 0
    shuffled = significance.paired_bootstrap(before, rng.permutation(before))  # the same rate, other episodes
    assert not shuffled.excludes_zero and shuffled.low < 0 < shuffled.high
    assert significance.paired_bootstrap(before, better) == gain  # seeded: the same table every time
    with pytest.raises(ValueError, match="equal, non-empty"):
        significance.paired_bootstrap([1.0], [1.0, 0.0])


def test_pairs_are_matched_by_seed_and_episode_whatever_the_order() -> None:
    before = [{"b": [1, 0.5], "a": [0, 0.0]}, {"a": [1, 1.0], "b": [1, 0.2]}]
    after = [{"a": [1, 0.9], "b": [1, 0.6]}, {"b": [0, 0.0], "a": [1, 1.0]}]
    assert significance.paired_values(before, after, 0) == ([0, 1, 1, 1], [1, 1, 1, 0])
    with pytest.raises(ValueError, match="different episodes"):
        significance.paired_values(before, [{"a": [1, 1.0]}, {"a": [1, 1.0]}], 0)


def test_ablation_tables_mark_which_claims_hold() -> None:
    rng = np.random.default_rng(0)
    episodes = [f"{i}_0" for i in range(300)]

    def row(rate: float) -> dict:
        return {"val_unseen": {"per_seed": per_seed_results(rng, episodes, rate)}}

    results = {"baseline (follower)": row(0.3), "co-grounding": row(0.8), "+ progress monitor": row(0.8)}
    lines = significance_tables(results, list(results), ["val_unseen"])
    claims = {line.split(" | ")[0]: line for line in lines if " > " in line}
    assert claims["| co-grounding > baseline (follower)"].split(" | ")[3] == "yes"  # 0.3 -> 0.8: real
    assert "[" in claims["| + progress monitor > co-grounding"]
    assert any(line.startswith("| co-grounding | 0.") and "[" in line for line in lines)  # seed intervals


def test_every_adjacent_pair_of_rows_is_tested_not_only_the_claims() -> None:
    rng = np.random.default_rng(1)
    episodes = [f"{i}_0" for i in range(200)]

    def row(rate: float) -> dict:
        success = (rng.random(len(episodes)) < rate).astype(float)
        per_episode = {e: [s, s * 0.9] for e, s in zip(episodes, success, strict=True)}
        return {
            "val_unseen": {
                "per_seed": [
                    {"final": {"success": success.mean(), "spl": 0.9 * success.mean()}, "per_episode": per_episode}
                ]
            }
        }

    names = ["vision-blind", "language-blind", "baseline (follower)", "co-grounding", "beam w/o PM", "beam + PM"]
    results = {name: row(0.2 + 0.1 * i) for i, name in enumerate(names)}
    lines = significance_tables(results, names, ["val_unseen"])
    tested = {line.split(" | ")[0] for line in lines if " > " in line or " vs " in line}
    assert tested == {
        "| language-blind vs vision-blind",
        "| baseline (follower) vs language-blind",
        "| co-grounding > baseline (follower)",  # a claim: tested once, as the claim
        "| beam w/o PM vs co-grounding",
        "| beam + PM > beam w/o PM",
    }


def test_two_ablation_runs_are_compared_row_by_row(tmp_path, capsys) -> None:
    rng = np.random.default_rng(1)
    episodes = [f"{i}_0" for i in range(400)]

    def results(rate: float) -> dict:
        per_seed = []
        for _ in range(3):
            success = rng.random(len(episodes)) < rate
            per_episode = {e: [bool(s), 0.8 * float(s)] for e, s in zip(episodes, success, strict=True)}
            per_seed.append({"final": {"success": float(success.mean())}, "per_episode": per_episode})
        return {"results": {"+ progress monitor": {"val_unseen": {"per_seed": per_seed}}, "random": {}}}

    before, after = tmp_path / "before.json", tmp_path / "after.json"
    before.write_text(json.dumps(results(0.4)))
    after.write_text(json.dumps(results(0.6)))
    assert significance.main([str(before), str(after)]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| + progress monitor")]
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[1] == "val_unseen" and cells[5] == "yes" and cells[7] == "yes"  # +0.2 SR over 1,200 pairs
    assert float(cells[4].split()[0]) == pytest.approx(float(cells[3]) - float(cells[2]), abs=2e-3)  # rounding

    # Against another row of the reference: the changed full agent against the reference's co-grounding.
    reference = results(0.6)
    reference["results"]["co-grounding"] = reference["results"].pop("+ progress monitor")
    before.write_text(json.dumps(reference))
    assert significance.main([str(before), str(after), "--against", "co-grounding"]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| + progress monitor")]
    assert row.startswith("| + progress monitor vs co-grounding | val_unseen |") and row.split(" | ")[5] == "no"
    assert significance.main([str(before), str(after), "--against", "follower"]) == 2
    assert "--against 'follower': no such row in the reference" in capsys.readouterr().err

    (tmp_path / "bad.json").write_text("[]")
    assert significance.main([str(before), str(tmp_path / "bad.json")]) == 2
    assert "bad.json: no 'results' mapping" in capsys.readouterr().err
