"""EpisodeStepper (one observation at a time) against run_inference on the same episodes.

The stepper is fed graph_sim observations exactly as the sim node would publish them
(its decisions go back by viewpoint id, as over ROS); the trajectories it walks must be
run_inference's, bit for bit, in every walking mode. The model is untrained and
seeded: the equality does not depend on the agent being any good, and this seed makes
episodes that stop at once, walk, hit the step limit and backtrack (also to the start).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, one_torch_thread, store, vocab, world  # noqa: F401  (fixtures)
from graph_sim import formats
from graph_sim.env import BatchEnv
from graph_sim.panorama import ORIENTATION_DIM, ActionSet
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.decoding import EVENT_BACKTRACK, EVENT_MAX_STEPS, GREEDY, PROGRESS, ROLLBACK
from selfmon_ros.agent.inference import run_inference
from selfmon_ros.agent.model import SelfMonitoringAgent
from selfmon_ros.agent.stepper import (
    Decision,
    EpisodeStepper,
    StepperError,
    encode_started,
    report_warnings,
    step_episodes,
)
from selfmon_ros.agent.vocab import Vocabulary

MAX_STEPS = 5
SEED = 1  # see the module docstring
TINY_CONFIG = SyntheticConfig(
    scale=0.05, dim=VIEW_DIM, train_paths_per_house=4, val_seen_paths_per_house=2, eval_paths_per_house=3
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("stepper_dataset")
    generate(root, TINY_CONFIG, progress=False)
    return root


@pytest.fixture(scope="module")
def episodes(dataset: Path) -> list[formats.InstructionEpisode]:
    return formats.expand_instructions(formats.load_episodes(dataset / "R2R_val_unseen.json"))


@pytest.fixture(scope="module")
def cfg() -> AgentConfig:
    return AgentConfig.preset("compact", feature_dim=VIEW_DIM + ORIENTATION_DIM, max_steps=MAX_STEPS)


@pytest.fixture(scope="module")
def model(cfg: AgentConfig, vocab: Vocabulary) -> SelfMonitoringAgent:
    torch.manual_seed(SEED)
    return SelfMonitoringAgent(cfg, len(vocab)).eval()


def walk(stepper: EpisodeStepper, world: World, store, episode) -> tuple[list, list[Decision]]:
    """One episode through a BatchEnv, the stepper answering by viewpoint id like a ROS agent."""
    env = BatchEnv(world, store.get, max_steps=stepper.max_moves)
    observation = env.reset([episode])[0]
    report = stepper.start(episode.instruction)
    decisions = []
    while not observation.done:
        decision = stepper.step(observation.actions)
        decisions.append(decision)
        if decision.viewpoint is None:
            assert decision.action == 0
            env.stop(0)
            break
        assert observation.actions.names[decision.action] == decision.viewpoint
        if decision.text_attention is not None:
            assert decision.text_attention.shape == (report.attention_length,)
            assert decision.text_attention.sum() == pytest.approx(1.0, abs=1e-4)
        observation = env.move_to(0, decision.viewpoint)
    return env.trajectories()[episode.instr_id], decisions


@pytest.mark.parametrize("mode", [GREEDY, PROGRESS, ROLLBACK])
def test_stepper_walks_run_inference_trajectories(model, vocab, cfg, world, store, episodes, mode):
    reference = run_inference(model, vocab, world, store.get, episodes, mode, cfg, batch_size=1)
    batched = run_inference(model, vocab, world, store.get, episodes, mode, cfg)
    stepper = EpisodeStepper(model, vocab, cfg, mode)
    order = sorted(range(len(episodes)), key=lambda i: episodes[i].scan)  # run_inference's order
    backtracks_to_start = 0
    for i in order:
        trajectory, decisions = walk(stepper, world, store, episodes[i])
        expected = reference.episodes[i]
        assert trajectory == expected.leaderboard, episodes[i].instr_id
        assert trajectory == batched.episodes[i].leaderboard, episodes[i].instr_id
        # Every decoder evaluation is one record, with the same progress estimate.
        # Every decoder evaluation is a record (the decision right after a walk back is the
        # resumed viewpoint's, not a new evaluation), with the same progress estimate.
        records = expected.records
        evaluations = [r for k, r in enumerate(records) if k == 0 or records[k - 1]["event"] != EVENT_BACKTRACK]
        evaluated = [d.progress for d in decisions if d.progress is not None]
        if mode != GREEDY:
            assert evaluated == pytest.approx([r["progress"] for r in evaluations], abs=1e-6)
        assert len(evaluated) == len(evaluations)
        backtracks_to_start += sum(r["event"] == EVENT_BACKTRACK and r["depth"] == 1 for r in expected.records)
    moves = [len(e.leaderboard) - 1 for e in reference.episodes]
    assert 0 in moves and any(m > 0 for m in moves)  # the seed gives both kinds of episode
    if mode != GREEDY:
        assert sum(e.backtracks for e in reference.episodes) > 0
    if mode == PROGRESS:
        assert backtracks_to_start > 0  # the start's id was found from geometry
    if mode == ROLLBACK:  # (its first move is never walked back)
        assert sum(e.rollbacks for e in reference.episodes) > 0


@pytest.mark.parametrize("mode", [GREEDY, PROGRESS, ROLLBACK])
def test_episodes_stepped_together_walk_as_one_at_a_time(model, vocab, cfg, world, store, episodes, mode):
    """Several episodes at once, each at its own step (a node's concurrent episodes), their
    decoder steps batched by step_episodes: the trajectories of one stepper walking them one by one."""
    reference = run_inference(model, vocab, world, store.get, episodes, mode, cfg, batch_size=1)
    first = EpisodeStepper(model, vocab, cfg, mode)
    steppers = [first] + [EpisodeStepper(model, vocab, cfg, mode, cache=first.cache) for _ in episodes[1:]]
    envs = [BatchEnv(world, store.get, max_steps=first.max_moves) for _ in episodes]
    observations = {i: envs[i].reset([episode])[0] for i, episode in enumerate(episodes)}
    for stepper, episode in zip(steppers, episodes, strict=True):
        stepper.start(episode.instruction)
    rounds = 0
    while observations:
        # A different subset each round: the episodes are at different steps, the batch changes.
        ready = [i for i in observations if (i + rounds) % 3 != 0] or list(observations)
        decisions = step_episodes([steppers[i] for i in ready], [observations[i].actions for i in ready])
        for i, decision in zip(ready, decisions, strict=True):
            assert isinstance(decision, Decision), decision
            if decision.viewpoint is None:
                envs[i].stop(0)
                del observations[i]
                continue
            observations[i] = envs[i].move_to(0, decision.viewpoint)
            if observations[i].done:
                del observations[i]
        rounds += 1
    for i, episode in enumerate(episodes):
        assert envs[i].trajectories()[episode.instr_id] == reference.episodes[i].leaderboard, episode.instr_id


def test_greedy_stops_at_max_steps_without_another_decoder_step(model, vocab, cfg, world, store, episodes):
    one_move = cfg.replace(max_steps=1)
    stepper = EpisodeStepper(model, vocab, one_move, GREEDY)
    env = BatchEnv(world, store.get, max_steps=3)  # a sim that allows more moves than the model makes
    for episode in episodes:
        observation = env.reset([episode])[0]
        stepper.start(episode.instruction)
        first = stepper.step(observation.actions)
        if first.viewpoint is not None:
            break
    else:
        pytest.fail("no episode whose first greedy decision is a move")
    hits_before = stepper.cache.hits + stepper.cache.misses
    decision = stepper.step(env.move_to(0, first.viewpoint).actions)
    assert decision == Decision(0, None, EVENT_MAX_STEPS, None, None)
    assert stepper.cache.hits + stepper.cache.misses == hits_before  # no decoder step
    with pytest.raises(StepperError, match="already ended"):
        stepper.step(observation.actions)


def test_instruction_report_names_unknown_words_and_truncation(model, vocab, cfg):
    stepper = EpisodeStepper(model, vocab, cfg, GREEDY)
    known = vocab.words[3]
    report = stepper.start(f"{known} zyzzyva {known} qwxlrp zyzzyva")
    assert report.unknown_words == ("zyzzyva", "qwxlrp")
    assert not report.truncated and report.token_count == 5 and report.attention_length == 6
    assert "encoded as <unk>: 'zyzzyva', 'qwxlrp'" in report_warnings(report, cfg.max_words)[0]

    report = stepper.start(" ".join([known] * 100))
    assert report.truncated and report.token_count == 100
    assert report.kept_tokens == cfg.max_words - 1 and report.attention_length == cfg.max_words
    assert "100 tokens, more than max_words - 1 = 79: kept the first 79" in report_warnings(report, cfg.max_words)[0]

    with pytest.raises(StepperError, match="empty"):
        stepper.start("  \n")


def test_bad_observations_and_modes_are_refused(model, vocab, cfg, world, store, episodes):
    stepper = EpisodeStepper(model, vocab, cfg, PROGRESS)
    env = BatchEnv(world, store.get)
    observed = env.reset([episodes[0]])[0].actions
    with pytest.raises(StepperError, match="no instruction yet"):
        stepper.step(observed)
    stepper.start(episodes[0].instruction)
    narrow = ActionSet(
        observed.names, observed.rel_headings, observed.rel_elevations, observed.distances, observed.features[:, :-1]
    )
    with pytest.raises(StepperError, match=f"expects feature_dim = {cfg.feature_dim}"):
        stepper.step(narrow)
    with pytest.raises(ValueError, match="distances has shape"):
        ActionSet(observed.names, observed.rel_headings, observed.rel_elevations, np.zeros(1), observed.features)
    stepper.step(observed)  # the refusals left the episode intact

    follower = SelfMonitoringAgent(cfg.replace(arch="follower"), len(vocab))
    with pytest.raises(ValueError, match="needs a progress monitor"):
        EpisodeStepper(follower, vocab, cfg.replace(arch="follower"), PROGRESS)
    with pytest.raises(ValueError, match="unknown stepping mode"):
        EpisodeStepper(model, vocab, cfg, "beam")


def test_instructions_started_together_are_encoded_as_one_batch(model, vocab, cfg, episodes, monkeypatch):
    """encode_started: one encoder call for the episodes a node starts together; each stepper's
    encoding is its instruction's alone, as wide, up to the last bits batching changes."""
    first = EpisodeStepper(model, vocab, cfg, GREEDY)
    steppers = [first] + [EpisodeStepper(model, vocab, cfg, GREEDY, cache=first.cache) for _ in episodes[1:3]]
    alone = EpisodeStepper(model, vocab, cfg, GREEDY)
    reports = [stepper.start(episode.instruction) for stepper, episode in zip(steppers, episodes, strict=False)]
    assert all(stepper.active for stepper in steppers)  # started, not yet encoded
    assert len({report.attention_length for report in reports}) > 1  # padded to the longest in the batch
    calls = []
    encode = first.cache.encode
    monkeypatch.setattr(first.cache, "encode", lambda *args: calls.append(args[0].shape) or encode(*args))
    encode_started(steppers)
    assert len(calls) == 1 and calls[0][0] == 3
    for stepper, episode, report in zip(steppers, episodes, reports, strict=False):
        alone.start(episode.instruction)
        encode_started([alone])
        batched, single = stepper.decoder.encoded, alone.decoder.encoded
        assert batched.context.shape == single.context.shape and batched.context.shape[1] == report.attention_length
        for name in ("context", "h", "c", "keys"):
            assert torch.allclose(getattr(batched, name), getattr(single, name), atol=1e-6), name
        assert torch.equal(batched.mask, single.mask)
    encode_started(steppers)  # nothing left to encode: no call
    assert len(calls) == 1


def test_the_first_steps_of_episodes_started_together_take_one_encoder_call(
    model, vocab, cfg, world, store, episodes, monkeypatch
):
    """step_episodes encodes the instructions not yet encoded first, in one call; int8 weights each alone."""
    for precision, expected_calls in ((cfg.weight_precision, 1), ("int8", 3)):
        config = cfg.replace(weight_precision=precision)
        first = EpisodeStepper(model, vocab, config, GREEDY)
        steppers = [first] + [EpisodeStepper(model, vocab, config, GREEDY, cache=first.cache) for _ in range(2)]
        envs = [BatchEnv(world, store.get, max_steps=first.max_moves) for _ in steppers]
        observed = [env.reset([episode])[0].actions for env, episode in zip(envs, episodes, strict=False)]
        for stepper, episode in zip(steppers, episodes, strict=False):
            stepper.start(episode.instruction)
        calls = []
        encode = first.cache.encode
        counted = lambda *args, encode=encode, calls=calls: calls.append(1) or encode(*args)  # noqa: E731
        monkeypatch.setattr(first.cache, "encode", counted)
        decisions = step_episodes(steppers, observed)
        assert all(isinstance(d, Decision) for d in decisions) and len(calls) == expected_calls, precision
