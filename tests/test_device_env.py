"""The training rollout on the model's device: BatchEnv's observations and training maths, no reads per step."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, dataset, graph_cache, tiny_config  # noqa: F401  (fixtures)
from graph_sim.env import SUCCESS_RADIUS, BatchEnv
from graph_sim.panorama import STOP
from selfmon_ros.agent.batching import encode_instructions
from selfmon_ros.agent.data import load_dataset_splits
from selfmon_ros.agent.device_env import DeviceEnv
from selfmon_ros.agent.device_greedy import DeviceWorld
from selfmon_ros.agent.distributed import Distributed
from selfmon_ros.agent.model import Encoded, SelfMonitoringAgent
from selfmon_ros.agent.runlog import Stopwatch
from selfmon_ros.agent.train import HostRollout, train, train_iteration
from selfmon_ros.agent.vocab import Vocabulary


def rollouts(data, cfg, device: str = "cpu", until_all_stopped: bool | None = None, radius: float = SUCCESS_RADIUS):
    """The host rollout and the device env of one dataset, both feeding a model on ``device``."""
    env = BatchEnv(data.world, data.feature, max_steps=cfg.max_steps, progress_radius=radius)
    world = DeviceWorld(data.world, data.feature, data.view_dim, torch.device(device), cfg.use_vision)
    return HostRollout(env, cfg, torch.device(device)), DeviceEnv(world, cfg.max_steps, radius, until_all_stopped)


@pytest.mark.parametrize(("use_vision", "radius"), [(True, SUCCESS_RADIUS), (False, 0.0)])
def test_the_device_env_observes_what_batch_env_observes_step_after_step(dataset: Path, use_vision, radius) -> None:
    """Two batches: one house, then three mixed (two registered by the second batch, at offsets past the first)."""
    data = load_dataset_splits(dataset, ["train", "val_unseen", "test"])
    train, unseen, test = (data.splits[s] for s in ("train", "val_unseen", "test"))
    batches = [train[:6], [*unseen[:3], train[6], *test[:2], *unseen[-2:]]]
    assert len({e.scan for e in batches[1]}) == 3
    cfg = tiny_config(use_vision=use_vision, feedback="sample", max_steps=15)
    host, device = rollouts(data, cfg, radius=radius)
    rng = np.random.default_rng(3)
    teachers, progress = set(), set()
    for episodes in batches:
        host.reset(episodes)
        device.reset(episodes)
        steps = 0
        while not host.done:
            expected, got = host.inputs(), device.inputs()
            width = expected.mask.shape[1]
            assert torch.equal(got.mask[:, :width], expected.mask) and not got.mask[:, width:].any()
            assert torch.allclose(got.features[:, :width], expected.features, atol=1e-6)
            assert not got.features[:, width:].any()
            for field in ("teacher", "progress", "active"):
                assert torch.equal(getattr(got, field), getattr(expected, field)), field
            teachers.update(expected.teacher.tolist())
            progress.update(expected.progress.tolist())
            # Off the teacher's way a third of the time, so teacher and target are seen away from the path too.
            counts = expected.mask.sum(dim=1).numpy()
            actions = torch.tensor(rng.integers(1, np.maximum(counts, 2)) % counts, dtype=torch.long)
            actions = torch.where(torch.from_numpy(rng.random(len(counts)) < 0.67), expected.teacher, actions)
            host.step(actions)
            device.step(actions)
            steps += 1
        assert device.done and steps > 2
    assert STOP in teachers and len(teachers) > 2 and min(progress) < 0.0 < max(progress) == 1.0


def test_an_action_outside_the_mask_ends_the_walk_where_it_stands(dataset: Path) -> None:
    data = load_dataset_splits(dataset, ["train"])
    episodes = data.splits["train"][:3]
    _, device = rollouts(data, tiny_config())
    device.reset(episodes)
    before = device.nodes.clone()
    width = device.inputs().mask.sum(dim=1)
    device.step(torch.tensor([int(width[0]), -1, 1]))
    assert device.finished.tolist() == [True, True, False] and torch.equal(device.nodes[:2], before[:2])
    assert device.nodes[2] != before[2]


def test_the_device_env_refuses_an_episode_as_batch_env_does_naming_it(dataset: Path) -> None:
    data = load_dataset_splits(dataset, ["train"])
    episode = data.splits["train"][0]
    _, device = rollouts(data, tiny_config())
    bad = dataclasses.replace(episode, path=[*episode.path[:-1], "nowhere"])
    with pytest.raises(KeyError, match=f"episode {episode.instr_id}: viewpoint nowhere is not in scan"):
        device.reset([episode, bad])


@pytest.mark.parametrize("feedback", ["teacher", "argmax"])
def test_a_training_iteration_on_the_device_env_is_the_host_ones_maths(dataset: Path, feedback) -> None:
    """Without dropout, the loss, every statistic, the batch-norm statistics and the updated
    weights agree with the host rollout's to float rounding (g(v) over the padded width)."""
    data = load_dataset_splits(dataset, ["train"])
    episodes = data.splits["train"][:8]
    vocab = Vocabulary.build([e.instruction for e in data.splits["train"]])
    cfg = tiny_config(feedback=feedback, feature_dropout=0.0, encoder_dropout=0.0)
    torch.manual_seed(0)
    models = [SelfMonitoringAgent(cfg, len(vocab)) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    stats, states = [], []
    for model, env in zip(models, rollouts(data, cfg), strict=True):
        # SGD: the gradients of the biases before a batch norm are float noise, which Adam would scale to full steps.
        optimizer = torch.optim.SGD(model.parameters(), lr=0.5)
        for _ in range(2):
            result = train_iteration(model, optimizer, env, vocab, cfg, episodes, Distributed(), Stopwatch())
        stats.append(result)
        states.append(model.state_dict())
    assert stats[1] == pytest.approx(stats[0], rel=1e-4, abs=1e-6)
    for name, value in states[0].items():
        assert torch.allclose(states[1][name].double(), value.double(), rtol=1e-4, atol=1e-5), name
    assert int(states[1]["project_features.0.num_batches_tracked"]) == int(
        states[0]["project_features.0.num_batches_tracked"]
    )


def test_steps_after_every_episode_ended_change_nothing(dataset: Path) -> None:
    """Stepped to max_steps (as on a GPU), the rollout gives the same loss and batch-norm statistics."""
    data = load_dataset_splits(dataset, ["train"])
    episodes = data.splits["train"][:8]
    vocab = Vocabulary.build([e.instruction for e in data.splits["train"]])
    cfg = tiny_config(feedback="teacher", feature_dropout=0.0, encoder_dropout=0.0, max_steps=12)
    torch.manual_seed(0)
    models = [SelfMonitoringAgent(cfg, len(vocab)) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    results = []
    for model, stops in zip(models, (True, False), strict=True):
        env = rollouts(data, cfg, until_all_stopped=stops)[1]
        optimizer = torch.optim.SGD(model.parameters(), lr=0.5)  # the gradients must agree too
        results.append(train_iteration(model, optimizer, env, vocab, cfg, episodes, Distributed(), Stopwatch()))
    assert results[0]["steps_per_episode"] < cfg.max_steps  # the early stop did cut the rollout short
    assert results[1] == pytest.approx(results[0], rel=1e-6)
    for (name, a), b in zip(models[0].state_dict().items(), models[1].state_dict().values(), strict=True):
        assert torch.allclose(a.double(), b.double(), rtol=1e-6, atol=1e-7), name


@pytest.mark.parametrize(
    ("rollout", "feedback", "first_read"),
    [
        ("host", "teacher", "totals"),
        ("host", "sample", "env.step"),
        ("host", "argmax", "env.step"),
        ("device", "teacher", "totals"),
        ("device", "sample", "totals"),
        ("device", "argmax", "totals"),
    ],
)
def test_a_training_step_reads_back_only_what_the_host_env_needs(dataset: Path, rollout, feedback, first_read) -> None:
    """On the meta device the first read of a value raises. With the device env, and with the
    host env under teacher forcing, it is the iteration's statistics, after every step and
    the optimizer's; otherwise the first step's actions, which the numpy environment needs
    (the one read per step on a GPU). The encoder, once per iteration, packs by lengths on
    the host: it runs on the CPU here."""
    data = load_dataset_splits(dataset, ["train"])
    episodes = data.splits["train"][:6]
    vocab = Vocabulary.build([e.instruction for e in episodes])
    cfg = tiny_config(feedback=feedback)
    on_cpu = SelfMonitoringAgent(cfg, len(vocab))
    model = copy.deepcopy(on_cpu).to(torch.device("meta"))
    tokens, lengths, _ = encode_instructions(vocab, [e.instruction for e in episodes], cfg.max_words)
    encoded = Encoded(*(None if t is None else t.detach().to("meta") for t in on_cpu.encode(tokens, lengths)))
    model.encode = lambda tokens, lengths: encoded
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    host, device = rollouts(data, cfg, device="meta")
    assert not device.until_all_stopped
    with pytest.raises((RuntimeError, NotImplementedError)) as raised:
        train_iteration(
            model, optimizer, host if rollout == "host" else device, vocab, cfg, episodes, Distributed(), Stopwatch()
        )
    failing = [entry for entry in raised.traceback if entry.frame.code.name == "train_iteration"][-1]
    assert first_read in str(failing.statement), str(failing.statement)


def test_train_on_device_runs_learns_and_says_where_it_rolled_out(dataset: Path, tmp_path: Path, capsys) -> None:
    cfg = tiny_config(iterations=4, eval_every=4, feedback="teacher", feature_dropout=0.0, encoder_dropout=0.0)
    result = train(cfg, dataset, tmp_path / "device", progress=True, on_device=True)
    assert "rollouts on the device" in capsys.readouterr().out
    host = train(cfg, dataset, tmp_path / "host", progress=True, on_device=False)
    assert "rollouts on the host" in capsys.readouterr().out
    # No random draws: the same batches give the same losses to float rounding.
    assert len(result.losses) == 4 and result.losses == pytest.approx(host.losses, rel=1e-4)
    assert (tmp_path / "device" / "last.pt").is_file()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize(
    ("rollout", "feedback", "per_step"),
    [("host", "teacher", 0), ("host", "sample", 1), ("device", "teacher", 0), ("device", "sample", 0)],
)
def test_on_a_gpu_a_training_step_synchronises_only_where_the_host_env_needs_the_actions(
    dataset: Path, rollout, feedback, per_step
) -> None:
    """Synchronising calls between two of the rollout's steps, counted by torch's sync debug mode."""
    import warnings

    data = load_dataset_splits(dataset, ["train"])
    episodes = data.splits["train"][:8]
    vocab = Vocabulary.build([e.instruction for e in episodes])
    cfg = tiny_config(feedback=feedback, device="cuda")
    model = SelfMonitoringAgent(cfg, len(vocab)).cuda()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    host, device = rollouts(data, cfg, device="cuda")
    env = device if rollout == "device" else host
    seen: list[int] = []
    step = env.step
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")

        def counted(actions):
            seen.append(len(caught))
            return step(actions)

        env.step = counted
        torch.cuda.set_sync_debug_mode("warn")
        try:
            train_iteration(model, optimizer, env, vocab, cfg, episodes, Distributed(), Stopwatch())
        finally:
            torch.cuda.set_sync_debug_mode("default")
    assert len(seen) == cfg.max_steps if rollout == "device" else len(seen) >= 2
    assert [b - a for a, b in zip(seen, seen[1:], strict=False)] == [per_step] * (len(seen) - 1)
