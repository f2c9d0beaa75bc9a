"""Greedy decoding, progress inference and beam search on a tiny generated benchmark.

The model is untrained (seeded), which is what these properties need: termination,
moves along graph edges, the relations between the modes, and the output files do not
depend on the agent being any good.
"""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, decoding_dataset, episodes, one_torch_thread, store, vocab, world  # noqa: F401  (fixtures)
from graph_sim import formats
from graph_sim.metrics import episode_metrics
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.world import World
from selfmon_ros.agent import folded
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.decoding import EVENT_BACKTRACK, MODES
from selfmon_ros.agent.inference import InferenceResult, evaluate_result, run_inference, write_outputs
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.vocab import Vocabulary

MAX_STEPS = 6
BEAM_SIZE = 4
BATCH_SIZE = 5  # not a divisor of the episode count, so the last batch is partial
SEED = 0
PEAKED = 30.0


@pytest.fixture(scope="module")
def cfg() -> AgentConfig:
    return AgentConfig.preset(
        "compact",
        feature_dim=VIEW_DIM + ORIENTATION_DIM,
        max_steps=MAX_STEPS,
        beam_size=BEAM_SIZE,
        batch_size=BATCH_SIZE,
    )


@pytest.fixture
def model(cfg: AgentConfig, vocab: Vocabulary) -> SelfMonitoringAgent:
    torch.manual_seed(SEED)
    return SelfMonitoringAgent(cfg, len(vocab)).eval()


@pytest.fixture
def infer(model, vocab, world, store, episodes, cfg):
    def run(
        mode: str, config: AgentConfig = cfg, agent: SelfMonitoringAgent | None = None, **kwargs
    ) -> InferenceResult:
        return run_inference(agent or model, vocab, world, store.get, episodes, mode, config, **kwargs)

    return run


def viewpoints(trajectory) -> list[str]:
    return [step[0] for step in trajectory]


def moves(trajectory) -> int:
    return len(trajectory) - 1


def patch_progress(model: SelfMonitoringAgent, monkeypatch: pytest.MonkeyPatch, slope: float) -> None:
    """Make every decoder step (g(v) or table) report progress ``slope`` per step above the previous one."""
    calls = {"n": 0}

    def rising(original):
        def step(*args, **kwargs):
            out = original(*args, **kwargs)
            calls["n"] += 1
            return out._replace(progress=torch.full_like(out.progress, slope * calls["n"]))

        return step

    monkeypatch.setattr(model, "step", rising(model.step))
    monkeypatch.setattr(folded, "step", rising(folded.step))


def assert_walks_graph_edges(result: InferenceResult, world: World) -> None:
    for episode in result.episodes:
        scan = world[episode.scan]
        for trajectory in (episode.final, episode.leaderboard):
            path = viewpoints(trajectory)
            stays = [a for a, b in zip(path, path[1:], strict=False) if a == b]
            assert not stays, f"{episode.instr_id}: a move that stays put"
            scan.path_length(path)  # raises on a step that is not a navigable edge


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_terminates_within_bounds_on_graph_edges(infer, world, episodes, vocab, cfg, mode):
    result = infer(mode)
    assert [e.instr_id for e in result.episodes] == [e.instr_id for e in episodes]
    assert_walks_graph_edges(result, world)
    for episode, source in zip(result.episodes, episodes, strict=False):
        assert episode.final[0] == (source.path[0], pytest.approx(source.heading), 0.0)
        assert episode.leaderboard[0][0] == source.path[0]
        assert episode.leaderboard[-1][0] == episode.final[-1][0]
        assert moves(episode.final) <= MAX_STEPS
        tokens = len(vocab.encode(source.instruction, cfg.max_words)[0])
        for record in episode.records:
            assert record["instr_id"] == source.instr_id
            assert len(record["text_attention"]) == tokens
            assert sum(record["text_attention"]) == pytest.approx(1.0, abs=1e-4)
            assert -1.0 <= record["progress"] <= 1.0
            if record["action"] is not None:
                assert 0 <= record["action"] <= record["candidates"]
                assert 0.0 < record["action_probability"] <= 1.0
    if mode == "greedy":
        assert all(e.leaderboard == e.final for e in result.episodes)
    if mode == "progress":
        for episode in result.episodes:
            assert episode.backtracks <= MAX_STEPS  # the default budget
            assert moves(episode.leaderboard) == moves(episode.final) + 2 * episode.backtracks
    if mode == "beam":
        for episode in result.episodes:
            per_depth = Counter(depth for depth, _ in episode.expanded)
            assert max(per_depth.values()) <= BEAM_SIZE
            assert max(per_depth) <= MAX_STEPS
        assert result.cache_hits > 0  # beams share projected viewpoints


def test_progress_inference_terminates_when_progress_always_falls(infer, model, world, monkeypatch):
    patch_progress(model, monkeypatch, slope=-1e-3)
    budget = 3
    result = infer("progress", max_backtracks=budget)
    assert_walks_graph_edges(result, world)
    for episode in result.episodes:
        backtracks = [r for r in episode.records if r["event"] == EVENT_BACKTRACK]
        assert episode.backtracks == len(backtracks) <= budget
        stopped_early = episode.records[-1]["event"] == "stop" and episode.backtracks < budget
        assert episode.backtracks == budget or stopped_early
        assert moves(episode.final) <= MAX_STEPS
        assert moves(episode.leaderboard) == moves(episode.final) + 2 * episode.backtracks
        assert episode.evaluations <= 1 + MAX_STEPS + budget
        for record in backtracks:  # every rejected move was walked back
            assert record["progress"] < record["previous_progress"]
    assert sum(e.backtracks for e in result.episodes) > 0


@pytest.mark.parametrize("setting", ["rising progress", "no backtracks"])
def test_progress_inference_reduces_to_greedy(infer, model, monkeypatch, setting):
    greedy = infer("greedy")
    if setting == "rising progress":
        patch_progress(model, monkeypatch, slope=1e-3)
        result = infer("progress")
    else:
        result = infer("progress", max_backtracks=0)
    assert result.final_trajectories() == greedy.final_trajectories()
    assert result.leaderboard_trajectories() == greedy.leaderboard_trajectories()
    assert all(e.backtracks == 0 for e in result.episodes)


def test_a_progress_margin_above_any_fall_is_greedy_and_zero_is_the_text_rule(infer):
    greedy, every_fall = infer("greedy"), infer("progress")
    never = infer("progress", progress_margin=2.0)  # estimates lie in [-1, 1]: no fall exceeds 2
    assert never.leaderboard_trajectories() == greedy.leaderboard_trajectories()
    assert all(e.backtracks == 0 for e in never.episodes)
    assert infer("progress", progress_margin=0.0).leaderboard_trajectories() == every_fall.leaderboard_trajectories()
    some = infer("progress", progress_margin=1e-3)
    assert 0 < sum(e.backtracks for e in some.episodes) <= sum(e.backtracks for e in every_fall.episodes)
    for episode in some.episodes:
        for record in episode.records:
            if record["event"] == EVENT_BACKTRACK:
                assert record["progress"] < record["previous_progress"] - 1e-3 + 1e-6
    with pytest.raises(ValueError, match="progress_margin must be >= 0"):
        infer("progress", progress_margin=-0.1)


def test_beam_of_one_is_greedy(infer, cfg):
    greedy = infer("greedy")
    beam = infer("beam", cfg.replace(beam_size=1))
    assert beam.final_trajectories() == greedy.final_trajectories()
    assert beam.leaderboard_trajectories() == greedy.leaderboard_trajectories()
    for b, g in zip(beam.episodes, greedy.episodes, strict=False):
        assert [r["action"] for r in b.records][: len(g.records)] == [r["action"] for r in g.records]


def test_beam_leaderboard_ends_with_final_path_with_same_ne_and_sr(infer, world, episodes):
    result = infer("beam")
    longer = 0
    for episode, source in zip(result.episodes, episodes, strict=False):
        final, walked = viewpoints(episode.final), viewpoints(episode.leaderboard)
        assert walked[-len(final) :] == final
        distance = world.distance_fn(source.scan)
        m_final = episode_metrics(final, source.path, distance)
        m_walked = episode_metrics(walked, source.path, distance)
        assert m_walked.nav_error == m_final.nav_error
        assert m_walked.success == m_final.success
        assert m_walked.oracle_success >= m_final.oracle_success
        assert m_walked.length >= m_final.length
        longer += m_walked.length > m_final.length
        # every viewpoint the search evaluated lies on the walked trajectory
        assert {vp for _, vp in episode.expanded} <= set(walked)
        # state factoring: no two beams expand the same viewpoint in the same step
        assert len(set(episode.expanded)) == len(episode.expanded)
    assert longer > 0  # the search explored beyond the final path somewhere
    summary = evaluate_result(result, world, episodes)
    assert summary["final"]["nav_error"] == pytest.approx(summary["leaderboard"]["nav_error"])
    assert summary["final"]["success"] == summary["leaderboard"]["success"]
    assert summary["leaderboard"]["length"] > summary["final"]["length"]


def test_beam_score_sums_action_and_normalised_progress_logs(infer):
    result = infer("beam")
    for episode in result.episodes:
        expected = sum(
            math.log(r["action_probability"]) + math.log((r["progress"] + 1.0) / 2.0) for r in episode.records
        )
        assert episode.records[-1]["action"] == 0  # every final path ends with STOP
        assert episode.score == pytest.approx(expected, abs=1e-3)
    assert len({e.score for e in result.episodes}) > 1


@pytest.mark.parametrize("mode", MODES)
def test_inference_is_deterministic(infer, mode):
    first, second = infer(mode), infer(mode)
    assert first.final_trajectories() == second.final_trajectories()
    assert first.leaderboard_trajectories() == second.leaderboard_trajectories()
    assert list(first.records()) == list(second.records())


def test_outputs_load_back(infer, tmp_path):
    result = infer("beam")
    paths = write_outputs(result, tmp_path / "out")
    submission = formats.load_submission(paths["submission"])
    final = formats.load_submission(paths["final"])
    assert submission == result.leaderboard_trajectories()
    assert final == result.final_trajectories()
    lines = paths["records"].read_text().splitlines()
    assert [json.loads(line) for line in lines] == list(result.records())
    assert {json.loads(lines[0])["instr_id"]} <= set(submission)


def test_model_mode_is_restored_and_bad_arguments_are_rejected(infer, model, cfg, vocab):
    model.train()
    infer("greedy")
    assert model.training
    with pytest.raises(ValueError, match="unknown inference mode 'sample'"):
        infer("sample")
    with pytest.raises(ValueError, match="max_backtracks"):
        infer("progress", max_backtracks=-1)
    blind = cfg.replace(progress_monitor=False)
    torch.manual_seed(SEED)
    no_monitor = SelfMonitoringAgent(blind, len(vocab)).eval()
    with pytest.raises(ValueError, match="progress monitor"):
        infer("progress", blind, agent=no_monitor)


@pytest.mark.parametrize("arch", ["follower", "selfmon"])
def test_beam_search_without_progress_monitor_ranks_by_action_probability(infer, world, cfg, vocab, arch):
    config = cfg.replace(arch=arch, progress_monitor=False)
    torch.manual_seed(SEED)
    agent = SelfMonitoringAgent(config, len(vocab)).eval()
    result = infer("beam", config, agent=agent)
    assert_walks_graph_edges(result, world)
    greedy = infer("greedy", config, agent=agent)
    one_beam = infer("beam", config.replace(beam_size=1), agent=agent)
    assert one_beam.final_trajectories() == greedy.final_trajectories()
    assert all(r["progress"] is None for r in result.records())


@pytest.mark.parametrize("monitor", [True, False])
def test_beam_early_stop_finds_the_same_paths_expanding_fewer_viewpoints(infer, world, cfg, vocab, monitor):
    config = cfg.replace(progress_monitor=monitor, beam_size=8)  # wide: many beams fall behind a finished one
    torch.manual_seed(SEED)
    agent = SelfMonitoringAgent(config, len(vocab)).eval()
    with torch.no_grad():  # peaked policies: a beam behind a finished one loses little per step, so a
        agent.action_query.weight.mul_(PEAKED)  # rule that prunes too much shows in the paths found
    full = infer("beam", config, agent=agent)
    early = infer("beam", config.replace(beam_early_stop=True), agent=agent)
    assert early.final_trajectories() == full.final_trajectories()
    assert_walks_graph_edges(early, world)
    for e, f in zip(early.episodes, full.episodes, strict=True):
        assert e.score == pytest.approx(f.score, abs=1e-5)
        assert [r["action"] for r in e.records] == [r["action"] for r in f.records]
        assert set(e.expanded) <= set(f.expanded)
        assert viewpoints(e.leaderboard)[-len(e.final) :] == viewpoints(e.final)
    assert sum(len(e.expanded) for e in early.episodes) < sum(len(f.expanded) for f in full.episodes)


def test_monitor_quality_pairs_estimates_with_targets_and_explains_failures(infer, world, episodes):
    from selfmon_ros.agent import monitor

    for mode in ("greedy", "progress"):
        result = infer(mode)
        quality = monitor.monitor_quality(result, world, episodes)
        walks = monitor.evaluated_steps(result, world, episodes)
        records = [e.records for e in result.episodes]
        evaluated = sum(1 for r in records for k in range(len(r)) if k == 0 or r[k - 1]["event"] != EVENT_BACKTRACK)
        assert quality["steps"] == sum(len(w) for w in walks) == evaluated
        assert -1.0 <= quality["pearson"] <= 1.0 and quality["mean_absolute_error"] >= 0.0
        assert sum(b["steps"] for b in quality["calibration"]) == quality["steps"]
        failed = sum(1 for e, s in zip(result.episodes, episodes, strict=True) if monitor.failure(e, s, world))
        assert sum(quality["failures"].values()) == failed


def test_auroc_is_the_rank_probability() -> None:
    from selfmon_ros.agent.monitor import auroc

    assert auroc(np.array([0.9, 0.8, 0.1, 0.2]), np.array([True, True, False, False])) == 1.0
    assert auroc(np.array([0.1, 0.2, 0.9, 0.8]), np.array([True, True, False, False])) == 0.0
    assert auroc(np.array([0.5, 0.5]), np.array([True, False])) == 0.5  # a tie counts half
    assert auroc(np.array([0.5, 0.6]), np.array([True, True])) is None


def test_a_relative_attention_monitor_decodes_in_every_mode(infer, cfg, vocab):
    """The monitor reading attention by relative position goes through beams' shared word rows too."""
    relative = cfg.replace(monitor_attention="relative")
    torch.manual_seed(SEED)
    agent = SelfMonitoringAgent(relative, len(vocab)).eval()
    greedy = infer("greedy", relative, agent)
    assert infer("beam", relative.replace(beam_size=1), agent).final_trajectories() == greedy.final_trajectories()
    for mode in ("progress", "rollback", "beam"):
        result = infer(mode, relative, agent)
        assert len(result.episodes) == len(greedy.episodes)
        assert all(r["progress"] is not None for e in result.episodes for r in e.records if r["event"] != "backtrack")
