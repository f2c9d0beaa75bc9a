"""The ablation report's table and figures from given results (training is exercised elsewhere)."""

from __future__ import annotations

import pytest

from selfmon_ros.agent.ablation_report import format_tables, plot_figures, write_figures
from selfmon_ros.agent.ablation_rows import EVALUATED, SPLITS, Decoding, run_name

METRIC_KEYS = ("nav_error", "success", "oracle_success", "spl", "ndtw", "length")


def _row(sr: float) -> dict:
    return {k: sr if k != "nav_error" else 10 * (1 - sr) for k in METRIC_KEYS}


def test_table_has_every_row_with_mean_and_spread():
    names = ["random", *[n for n, _, _ in EVALUATED]]
    results = {
        n: {s: {"final": _row(0.1 * i), "final_std": _row(0.01), "leaderboard": _row(0.1 * i)} for s in SPLITS}
        for i, n in enumerate(names)
    }
    table = format_tables(results, iterations=2000, seeds=[0, 1])
    assert "2 seed(s) (0, 1)" in table and "2000 training iterations" in table
    for name in names:
        assert f"| {name} |" in table
    assert "0.300 ± 0.010" in table  # SR of the 4th row (index 3), with its spread
    for row in ("+ progress inference (text rule)", "+ progress inference (rollback)", "beam + PM"):
        assert table.count(f"| {row} | val_") == 2  # leaderboard-style rows per split
    # both kinds of progress inference decode the "+ progress monitor" model
    assert {(run, mode) for name, run, mode in EVALUATED if name.startswith("+ progress inference")} == {
        ("selfmon", "progress"),
        ("selfmon", "rollback"),
    }
    assert "rollback with 5 candidates" in table
    single = format_tables(results, iterations=10, seeds=[0])
    assert "±" not in single
    options = format_tables(results, iterations=10, seeds=[0], decoding=Decoding(7, 0.05, 3))
    assert "beam rows with 7 beams, rollback with 3 candidates, the text rule with margin 0.05" in options


def test_seed_zero_keeps_the_plain_run_name():
    assert run_name("selfmon", 0) == "selfmon" and run_name("selfmon", 2) == "selfmon_s2"


def test_figures_are_written(tmp_path):
    steps = [{"progress": 0.1 * t, "text_attention": [1.0 if i == t else 0.0 for i in range(5)]} for t in range(4)]
    plot_figures([("1_0", True, steps), ("2_0", False, steps[:2])], tmp_path)
    assert (tmp_path / "attention.png").stat().st_size > 1000
    assert (tmp_path / "progress.png").stat().st_size > 1000


def test_figures_are_skipped_when_the_full_agent_row_is(tmp_path):
    """`--skip "+ progress monitor"` leaves no records to draw: the run still writes its table."""
    results = {"vision-blind": {}}
    assert write_figures(results, tmp_path) is False and not list(tmp_path.iterdir())
    steps = [{"progress": 0.5, "text_attention": [1.0, 0.0]}]
    results.update(_records=[("1_0", True, steps)], _figure_split="val_seen")
    assert write_figures(results, tmp_path) is True and results == {"vision-blind": {}}
    assert (tmp_path / "attention.png").is_file()


def test_training_curves_read_each_runs_log_and_are_drawn_only_when_there_is_one(tmp_path):
    import json

    from selfmon_ros.agent.ablation_report import plot_training_curves
    from selfmon_ros.agent.ablation_rows import TRAINED

    assert plot_training_curves(tmp_path, TRAINED, [0, 1], tmp_path) is None  # no run trained yet
    for seed in (0, 1):
        run = tmp_path / run_name(TRAINED[0].run, seed)
        run.mkdir()
        lines = [{"iteration": i, "train": {"loss": 1.0}, "held": {"success": i / 1e3 + seed / 10}} for i in (250, 500)]
        (run / "log.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    path = plot_training_curves(tmp_path, TRAINED, [0, 1], tmp_path)
    assert path == tmp_path / "training.png" and path.stat().st_size > 1000


def test_failure_table_sums_each_rows_failures_over_seeds():
    from selfmon_ros.agent.ablation_report import failure_table
    from selfmon_ros.agent.monitor import NEVER_NEAR, PASSED, STOPPED_SHORT

    def seed(passed: int, short: int, never: int) -> dict:
        return {"failures": {PASSED: passed, STOPPED_SHORT: short, NEVER_NEAR: never}}

    results = {
        "co-grounding": {"val_unseen": {"per_seed": [seed(1, 2, 1), seed(3, 0, 1)]}},
        "random": {"val_unseen": {"final": {}}},  # no per-seed runs: no line
    }
    lines = failure_table(results, ["random", "co-grounding"], ["val_unseen"])
    assert "| co-grounding | val_unseen | 8 | 4 (50%) | 2 (25%) | 2 (25%) |" in lines
    assert not any(line.startswith("| random") for line in lines)
    assert failure_table({"random": {"val_unseen": {}}}, ["random"], ["val_unseen"]) == []


def test_tables_are_written_again_from_a_saved_results_file(tmp_path, capsys):
    """`--tables-from`: an older report's results.json gets today's tables; nothing is trained or evaluated."""
    import json

    import numpy as np

    from fixtures import per_seed_results
    from selfmon_ros.agent.ablation import main

    rng = np.random.default_rng(2)
    episodes = [f"{i}_0" for i in range(200)]

    def entry(rate: float) -> dict:
        per_seed = per_seed_results(rng, episodes, rate)
        return {"per_seed": per_seed, "final": _row(rate), "final_std": _row(0.01), "leaderboard": _row(rate)}

    rows = {"vision-blind": 0.2, "language-blind": 0.1, "baseline (follower)": 0.5, "co-grounding": 0.7}
    saved = {"results": {name: {"val_unseen": entry(rate)} for name, rate in rows.items()}, "iterations": 3000}
    saved["seeds"] = [0, 1, 2]
    results_file = tmp_path / "results.json"
    results_file.write_text(json.dumps(saved))
    out = tmp_path / "report"
    assert main(["--tables-from", str(results_file), "--out", str(out), "--beam-size", "9"]) == 0
    table = (out / "table.md").read_text()
    assert "3000 training iterations" in table and "3 seed(s) (0, 1, 2)" in table
    assert "beam rows with 9 beams" in table  # an older file records no decoding: the command's options
    assert "| co-grounding > baseline (follower) | val_unseen |" in table  # the paper's claim
    (pair,) = [line for line in table.splitlines() if line.startswith("| language-blind vs vision-blind")]
    assert pair.split(" | ")[3] == "yes"  # 0.1 against 0.2 over 600 pairs: real
    assert f"wrote {out / 'table.md'}" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["table.md"]

    saved["decoding"] = {"beam_size": 15, "progress_margin": 0.05, "rollback_width": 3}
    results_file.write_text(json.dumps(saved))
    assert main(["--tables-from", str(results_file), "--out", str(out), "--beam-size", "9"]) == 0
    assert (
        "beam rows with 15 beams, rollback with 3 candidates, the text rule with margin 0.05"
        in (out / "table.md").read_text()
    )

    saved["decoding"] = {"beams": 15}
    results_file.write_text(json.dumps(saved))
    assert main(["--tables-from", str(results_file), "--out", str(out)]) == 2
    assert (
        "results.json: 'decoding' is not ['beam_size', 'progress_margin', 'rollback_width']" in capsys.readouterr().err
    )

    runs = tmp_path / "runs"  # with --runs, the curves come from the runs' logs
    del saved["decoding"]
    results_file.write_text(json.dumps(saved))
    assert main(["--tables-from", str(results_file), "--out", str(out), "--runs", str(runs)]) == 2
    assert f"--runs {runs}: no training log" in capsys.readouterr().err
    for seed in (0, 2):
        (runs / run_name("cogrounding", seed)).mkdir(parents=True)
        lines = [{"iteration": i, "held": {"success": 0.1 * i / 250}} for i in (250, 500)]
        (runs / run_name("cogrounding", seed) / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    assert main(["--tables-from", str(results_file), "--out", str(out), "--runs", str(runs)]) == 0
    assert f"wrote {out / 'table.md'} and {out / 'training.png'}" in capsys.readouterr().err
    assert (out / "training.png").stat().st_size > 0
    curves = (out / "table.md").read_text().split("Training curves in numbers: mean held SR")[1]
    assert "| row | 250 | 500 | late slope | best at (per seed) |" in curves  # a short run: every logged iteration
    assert "| co-grounding | 0.100 | 0.200 |  | -, - |" in curves  # too few points to fit; no best logged

    (tmp_path / "bad.json").write_text('{"results": {}}')
    assert main(["--tables-from", str(tmp_path / "bad.json"), "--out", str(out)]) == 2
    assert "bad.json: not an ablation's results.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # rows to run need somewhere to keep their runs
        main(["--out", str(out)])
    assert usage.value.code == 2 and "--runs is required" in capsys.readouterr().err
    by_path = ["--connectivity", str(tmp_path), "--runs", str(runs), "--out", str(out)]
    assert main(by_path) == 2  # a dataset by path needs its episode files: a usage error, like the others
    assert "--connectivity needs --train-episodes, --val-episodes and --eval-episodes" in capsys.readouterr().err


def test_several_runs_of_one_protocol_are_pooled(tmp_path, capsys):
    """`--tables-from A B`: the claims over every training at once, rows trained differently left out by name."""
    import json

    import numpy as np

    from fixtures import per_seed_results
    from selfmon_ros.agent.ablation import main
    from selfmon_ros.agent.ablation_rows import TRAINED

    rng = np.random.default_rng(5)
    episodes = [f"{i}_0" for i in range(150)]
    rates = {"vision-blind": 0.2, "baseline (follower)": 0.5, "co-grounding": 0.6}
    files = []
    for index, blind_iterations in enumerate((3000, 8000)):
        results = {n: {"val_unseen": {"per_seed": per_seed_results(rng, episodes, r)}} for n, r in rates.items()}
        runs = {
            run_name(row.run, seed): {"iterations": blind_iterations if row.run == "vision_blind" else 3000}
            for row in TRAINED
            for seed in (0, 1, 2)
        }
        saved = {"results": results, "iterations": 3000, "seeds": [0, 1, 2], "runs": runs}
        files.append(tmp_path / f"run{index}.json")
        files[-1].write_text(json.dumps(saved))
    out = tmp_path / "pooled"
    assert main(["--tables-from", *map(str, files), "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "2 runs of one protocol pooled, 6 trainings per row" in table
    assert "vision-blind: not trained alike (iterations per seed:" in table and "(8000, 8000, 8000)" in table
    assert "| vision-blind |" not in table  # not in the SR table either
    saved = json.loads(files[0].read_text())
    saved["results"]["co-grounding"]["val_seen"] = saved["results"]["co-grounding"].pop("val_unseen")
    files[0].write_text(json.dumps(saved))  # a row evaluated on another split in one file: named, not pooled
    assert main(["--tables-from", *map(str, files), "--out", str(tmp_path / "other")]) == 0
    assert (
        "- co-grounding: not evaluated per seed on val_unseen in every file"
        in (tmp_path / "other/table.md").read_text()
    )
    saved["results"]["co-grounding"]["val_unseen"] = saved["results"]["co-grounding"].pop("val_seen")
    files[0].write_text(json.dumps(saved))
    (claim,) = [line for line in table.splitlines() if line.startswith("| co-grounding > baseline (follower) |")]
    pooled = [json.loads(f.read_text())["results"] for f in files]
    deltas = [
        after["per_episode"][e][0] - before["per_episode"][e][0]
        for results in pooled
        for before, after in zip(
            results["baseline (follower)"]["val_unseen"]["per_seed"],
            results["co-grounding"]["val_unseen"]["per_seed"],
            strict=True,
        )
        for e in episodes
    ]
    assert claim.split(" | ")[2].startswith(f"{np.mean(deltas):+.3f} [")  # every (training, episode) pair
    assert f"wrote {out / 'table.md'}" in capsys.readouterr().err

    assert main(["--tables-from", *map(str, files), "--out", str(out), "--runs", str(tmp_path)]) == 2
    assert "--runs draws one run's training curves" in capsys.readouterr().err
    saved = json.loads(files[1].read_text())
    saved["decoding"] = {"beam_size": 5, "progress_margin": 0.0, "rollback_width": 5}
    files[1].write_text(json.dumps(saved))
    assert main(["--tables-from", *map(str, files), "--out", str(out)]) == 2
    assert f"the runs decoded differently: {files[0]}: beam rows with 15 beams" in capsys.readouterr().err
    assert (out / "table.md").read_text() == table  # a refused pooling leaves the table it found


def test_the_late_slope_is_fitted_over_the_last_quarter_of_training():
    """A row still rising shows it; a row that swings around a plateau fits near zero, whatever its last point."""
    from selfmon_ros.agent.ablation_report import _late_slope

    rising = {i: 0.1 + 0.05 * i / 1000 for i in range(500, 8001, 500)}
    assert _late_slope(rising) == pytest.approx(0.05)
    early_then_flat = {**{i: 0.1 * i / 1000 for i in range(500, 6000, 500)}, **{i: 0.6 for i in range(6000, 8001, 250)}}
    swinging = {i: v + (0.02 if i == 8000 else 0.0) for i, v in early_then_flat.items()}
    last_gain_per_1000 = (swinging[8000] - swinging[7750]) * 4  # 0.08: what the last two evaluations would say
    assert abs(_late_slope(swinging)) < 0.01 < last_gain_per_1000
    assert _late_slope({1000: 0.1, 2000: 0.2}) is None  # too few evaluations to fit


def test_a_resumed_run_costs_the_time_of_all_its_sessions():
    """elapsed_s starts again at each --resume: 8000 iterations resumed at 4000 took both sessions' time."""
    from selfmon_ros.agent.runlog import training_seconds

    first = [{"iteration": i, "elapsed_s": 0.25 * i} for i in range(500, 4001, 500)]  # 1000 s
    second = [{"iteration": 4000 + i, "elapsed_s": 0.3 * i} for i in range(500, 4001, 500)]  # 1200 s
    assert training_seconds(first) == 1000.0
    assert training_seconds(first + second) == 2200.0


def test_results_name_the_torch_build_and_cpu_kernels_the_rows_ran_on():
    """Trainings on two machines differ in their float arithmetic: results.json says which this was."""
    import torch

    from selfmon_ros.agent.ablation import _environment

    environment = _environment()
    assert environment["torch"] == torch.__version__
    assert environment["cpu_capability"] == torch.backends.cpu.get_cpu_capability() != ""
    assert set(environment) == {"torch", "cpu_capability", "machine", "python"}
