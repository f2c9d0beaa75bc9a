"""Progress inference as the released code runs it (mode ``rollback``) on a tiny generated benchmark.

The model is untrained (seeded): the properties checked here (walks along graph edges
within the move budget, the decisions of the released algorithm, its reductions to
greedy decoding, batch-size invariance) do not depend on the agent being any good. The
released algorithm is re-implemented below the plain way, teleporting to every candidate
of a viewpoint at once; the walking implementation must take the same decisions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, decoding_dataset, episodes, one_torch_thread, store, vocab, world  # noqa: F401  (fixtures)
from graph_sim.panorama import ORIENTATION_DIM, STOP, candidate_features, navigable
from selfmon_ros.agent import folded
from selfmon_ros.agent.batching import encode_instructions
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.decoding import (
    EVENT_BACKTRACK,
    GREEDY,
    ROLLBACK,
    ROLLBACK_WIDTH,
    View,
    evaluate,
    max_moves,
    ranked_actions,
    single_row,
    take_rows,
)
from selfmon_ros.agent.folded import ProjectionCache
from selfmon_ros.agent.inference import InferenceResult, run_inference
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.rollback import RollbackSearch

MAX_STEPS = 6
BATCH_SIZE = 5
SEED = 0


@pytest.fixture(scope="module")
def cfg() -> AgentConfig:
    return AgentConfig.preset(
        "compact", feature_dim=VIEW_DIM + ORIENTATION_DIM, max_steps=MAX_STEPS, batch_size=BATCH_SIZE
    )


@pytest.fixture
def model(cfg: AgentConfig, vocab) -> SelfMonitoringAgent:
    torch.manual_seed(SEED)
    return SelfMonitoringAgent(cfg, len(vocab)).eval()


@pytest.fixture
def infer(model, vocab, world, store, episodes, cfg):
    def run(mode: str, **kwargs) -> InferenceResult:
        return run_inference(model, vocab, world, store.get, episodes, mode, cfg, **kwargs)

    return run


def viewpoints(trajectory) -> list[str]:
    return [step[0] for step in trajectory]


@torch.no_grad()
def released(model, cfg, vocab, world, store, episode, width: int) -> list[str]:
    """The released algorithm for one episode, as written there: every candidate evaluated at once."""
    scan = world[episode.scan]
    cache = ProjectionCache(model)

    def view(viewpoint: str, heading: float) -> tuple[list, View]:
        cands = navigable(scan, viewpoint, heading, 0.0)
        features = candidate_features(np.asarray(store.get(episode.scan, viewpoint)), cands)
        return cands, View((viewpoint, heading), viewpoint, tuple(c.viewpoint for c in cands), features)

    tokens, lengths, _ = encode_instructions(vocab, [episode.instruction], cfg.max_words)
    encoded = model.encode(tokens, lengths)
    cands, here = view(episode.path[0], float(episode.heading))
    rows = evaluate(model, cfg, cache, encoded, model.initial_state(encoded), [here])
    last = single_row(rows.output, rows.table, 0, len(here.targets) + 1)
    log_probs, sums, threshold, path = rows.log_probs[0], [0.0], -math.inf, [episode.path[0]]
    for _ in range(cfg.max_steps):
        ranked = ranked_actions(log_probs)[:width]
        scored = sorted(((s + log_probs[a], rank) for rank, a in enumerate(ranked) for s in sums), key=lambda x: -x[0])[
            :width
        ]
        sums = [s for s, _ in scored]
        actions = [ranked[rank] for rank in dict.fromkeys(rank for _, rank in scored)]
        seen = [(cands, here) if a == STOP else view(cands[a - 1].viewpoint, cands[a - 1].heading) for a in actions]
        n = len(actions)
        copies = torch.zeros(n, dtype=torch.long)
        state = model.advance(*take_rows(*last, copies), torch.tensor(actions))
        batch = evaluate(model, cfg, cache, encoded.select(copies), state, [v for _, v in seen])
        progress = batch.progress
        rising = [i for i in range(n) if progress[i] > threshold]
        i = rising[0] if rising else int(np.argmax(progress))
        threshold = progress[i]
        if actions[i] == STOP:
            break
        cands, here = seen[i]
        path.append(here.viewpoint)
        log_probs = batch.log_probs[i]
        last = single_row(batch.output, batch.table, i, len(here.targets) + 1)
    return path


def test_walks_are_graph_walks_within_the_move_budget(infer, world, episodes):
    for width in (ROLLBACK_WIDTH, 2):
        result = infer(ROLLBACK, rollback_width=width)
        for episode, source in zip(result.episodes, episodes, strict=True):
            final, walked = viewpoints(episode.final), viewpoints(episode.leaderboard)
            assert final[0] == walked[0] == source.path[0] and walked[-1] == final[-1]
            world[episode.scan].path_length(walked)  # raises on a step that is not a navigable edge
            assert all(a != b for a, b in zip(walked, walked[1:], strict=False))
            assert len(final) - 1 <= MAX_STEPS
            assert len(walked) - 1 <= max_moves(MAX_STEPS, ROLLBACK, width=width)
            # every excursion is walked back once; the moves taken are the final path
            assert len(walked) - 1 == len(final) - 1 + 2 * episode.backtracks
            for record in episode.records:
                if record["event"] == EVENT_BACKTRACK:  # a candidate is left when it did not raise the estimate
                    assert record["progress"] <= record["previous_progress"]
        assert sum(e.backtracks for e in result.episodes) > 0
        assert sum(e.rollbacks for e in result.episodes) > 0


@pytest.mark.parametrize("width", [1, 3, ROLLBACK_WIDTH])
def test_decisions_are_the_released_algorithms(infer, model, cfg, vocab, world, store, episodes, width):
    result = infer(ROLLBACK, rollback_width=width)
    for episode, source in zip(result.episodes, episodes, strict=True):
        assert viewpoints(episode.final) == released(model, cfg, vocab, world, store, source, width), source.instr_id


def test_width_one_is_greedy(infer):
    greedy, one = infer(GREEDY), infer(ROLLBACK, rollback_width=1)
    assert one.final_trajectories() == greedy.final_trajectories()
    assert one.leaderboard_trajectories() == greedy.leaderboard_trajectories()
    for o, g in zip(one.episodes, greedy.episodes, strict=True):
        assert [r["action"] for r in o.records if r["action"] is not None] == [
            r["action"] for r in g.records if r["action"] is not None
        ]


def patch_progress(model, monkeypatch, estimate) -> None:
    """Every decoder step reports ``estimate(n)`` as every row's progress, n counting the steps."""
    calls = {"n": 0}

    def patched(original):
        def step(*args, **kwargs):
            out = original(*args, **kwargs)
            calls["n"] += 1
            return out._replace(progress=torch.full_like(out.progress, estimate(calls["n"])))

        return step

    monkeypatch.setattr(model, "step", patched(model.step))
    monkeypatch.setattr(folded, "step", patched(folded.step))


def test_a_rising_estimate_takes_the_first_candidate_a_flat_one_rolls_back_everywhere(infer, model, monkeypatch):
    greedy = infer(GREEDY)
    patch_progress(model, monkeypatch, lambda n: 1e-3 * n)
    rising = infer(ROLLBACK)
    assert rising.leaderboard_trajectories() == greedy.leaderboard_trajectories()
    assert all(e.backtracks == 0 and e.rollbacks == 0 for e in rising.episodes)

    patch_progress(model, monkeypatch, lambda n: 0.25)
    flat = infer(ROLLBACK)
    # Nothing ever rises above the first estimate: every viewpoint after the first rolls back
    # to the best of equal estimates, the most probable candidate.
    assert flat.final_trajectories() == greedy.final_trajectories()
    for f, g in zip(flat.episodes, greedy.episodes, strict=True):
        decided = len(g.final) - 1 if len(g.final) - 1 < MAX_STEPS else MAX_STEPS - 1  # viewpoints after the start
        assert f.rollbacks == decided
    assert sum(len(f.leaderboard) > len(f.final) for f in flat.episodes) > 0


def test_candidates_are_the_released_beams():
    search = RollbackSearch.__new__(RollbackSearch)
    search.width = 5
    probabilities = np.log(np.array([0.5, 0.3, 0.1, 0.06, 0.04]))
    order = [0, 1, 2, 3, 4]
    trials, sums = search._candidates([0.0], probabilities)  # the start: one beam, its 5 best actions
    assert trials == order and sums == pytest.approx(probabilities.tolist())
    # Five beams at one viewpoint: their sums S_q + log pi(a) decide which actions stay candidates.
    apart = [0.0, -5.0, -6.0, -7.0, -8.0]
    assert search._candidates(apart, probabilities)[0] == order  # one beam dominates: all of its actions
    close = [0.0, -0.01, -0.02, -0.03, -0.04]
    trials, sums = search._candidates(close, probabilities)
    assert trials == [0]  # equal beams: the best action of each, the same one five times
    assert sums == pytest.approx([s + probabilities[0] for s in close])
    stop_masked = np.array([math.log(0.7), -math.inf, math.log(0.3)])
    assert search._candidates([0.0, -0.5], stop_masked)[0] == [0, 2]  # padded actions never are candidates


def test_batch_size_does_not_change_anything(infer):
    one, seven = infer(ROLLBACK, batch_size=1), infer(ROLLBACK, batch_size=7)
    assert one.leaderboard_trajectories() == seven.leaderboard_trajectories()
    assert one.final_trajectories() == seven.final_trajectories()
    assert [(e.backtracks, e.rollbacks) for e in one.episodes] == [(e.backtracks, e.rollbacks) for e in seven.episodes]
    exact = ("instr_id", "step", "depth", "viewpoint", "event", "action", "action_viewpoint", "action_rank")
    for a, b in zip(one.records(), seven.records(), strict=True):
        assert {k: a.get(k) for k in exact} == {k: b.get(k) for k in exact}
        # floats are rounded to 6 decimals: another batch may round the last one the other way
        assert a["progress"] == pytest.approx(b["progress"], abs=2e-6)
        assert a["text_attention"] == pytest.approx(b["text_attention"], abs=2e-6)


def test_bad_settings_are_refused(infer, cfg, vocab, world, store, episodes):
    with pytest.raises(ValueError, match="rollback_width must be >= 1, got 0"):
        infer(ROLLBACK, rollback_width=0)
    blind = cfg.replace(progress_monitor=False)
    torch.manual_seed(SEED)
    agent = SelfMonitoringAgent(blind, len(vocab)).eval()
    with pytest.raises(ValueError, match="needs a progress monitor"):
        run_inference(agent, vocab, world, store.get, episodes, ROLLBACK, blind)
