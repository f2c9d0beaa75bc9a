"""Greedy decoding with the world on the model's device: the host decoder's results, no reads per step."""

from __future__ import annotations

import copy
from collections import Counter

import numpy as np
import pytest
import torch

from agent_data import VIEW_DIM, decoding_dataset, episodes, one_torch_thread, store, vocab, world  # noqa: F401  (fixtures)
from fixtures import make_records, make_scan
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.world import Scan, World
from selfmon_ros.agent import device_greedy
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.device_greedy import DeviceWorld
from selfmon_ros.agent.inference import WorldDecoder, run_inference
from selfmon_ros.agent.model import Encoded, SelfMonitoringAgent

MAX_STEPS = 6
FLOAT_FIELDS = ("progress", "action_probability")


def agent(vocab, arch: str = "selfmon", use_vision: bool = True, seed: int = 2) -> SelfMonitoringAgent:
    cfg = AgentConfig.preset(
        "compact",
        feature_dim=VIEW_DIM + ORIENTATION_DIM,
        max_steps=MAX_STEPS,
        batch_size=5,
        arch=arch,
        use_vision=use_vision,
        progress_monitor=arch == "selfmon",
    )
    torch.manual_seed(seed)
    return SelfMonitoringAgent(cfg, len(vocab)).eval()


def assert_same_records(host: list[dict], device: list[dict]) -> None:
    assert len(host) == len(device)
    for a, b in zip(host, device, strict=True):
        exact = {k: v for k, v in a.items() if k not in (*FLOAT_FIELDS, "text_attention")}
        assert exact == {k: v for k, v in b.items() if k in exact} and a.keys() == b.keys()
        for field in FLOAT_FIELDS:
            assert b[field] == pytest.approx(a[field], abs=2e-6)
        assert b["text_attention"] == pytest.approx(a["text_attention"], abs=2e-6)


@pytest.mark.parametrize(
    ("arch", "use_vision", "seed"), [("selfmon", True, 2), ("selfmon", False, 4), ("follower", True, 0)]
)
def test_on_device_greedy_takes_the_host_decoders_walks_and_records(
    vocab, world, store, episodes, arch, use_vision, seed
):
    model = agent(vocab, arch, use_vision, seed)
    cfg = model.cfg
    host = run_inference(model, vocab, world, store.get, episodes, "greedy", cfg, on_device=False)
    device = run_inference(model, vocab, world, store.get, episodes, "greedy", cfg, on_device=True)
    lengths = Counter(len(e.final) - 1 for e in host.episodes)
    assert len(lengths) >= 3 and max(lengths) >= 2, lengths  # seeds whose walks have several lengths
    for a, b in zip(host.episodes, device.episodes, strict=True):
        assert (a.instr_id, a.final, a.leaderboard, a.expanded) == (b.instr_id, b.final, b.leaderboard, b.expanded)
        assert b.backtracks == b.rollbacks == 0
        assert_same_records(a.records, b.records)


def test_stepping_stopped_walks_on_changes_nothing(vocab, world, store, episodes):
    model = agent(vocab)
    decoder = WorldDecoder(model, vocab, world, store.get, model.cfg)
    chunk = episodes[:7]
    with torch.no_grad():
        early = decoder.walk_on_device(chunk, until_all_stopped=True)
        full = decoder.walk_on_device(chunk, until_all_stopped=False)
    assert [(e.final, e.records) for e in early] == [(e.final, e.records) for e in full]
    assert any(len(e.final) - 1 < MAX_STEPS for e in early)  # some walks stopped early and were stepped on


def test_the_step_loop_reads_no_value(vocab, world, store, episodes):
    """On the meta device a tensor has a shape and no data: ``.item()``, ``bool()``, ``.tolist()``,
    boolean-mask indexing and every other read that would wait for a GPU fail there."""
    model = agent(vocab)
    decoder = WorldDecoder(model, vocab, world, store.get, model.cfg)
    chunk = episodes[:4]
    with torch.no_grad():
        encoded, _, (tables, nodes, headings) = decoder.device_inputs(chunk)
        meta = torch.device("meta")
        on_meta = copy.deepcopy(model).to(meta)
        inputs = (
            Encoded(*(None if t is None else t.to(meta) for t in encoded)),
            {name: t.to(meta) for name, t in tables.items()},
            nodes.to(meta),
            headings.to(meta),
        )
        walks = device_greedy.walk_greedy(on_meta, *inputs, MAX_STEPS)
        with pytest.raises((RuntimeError, NotImplementedError)):  # the guard itself is a read
            device_greedy.walk_greedy(on_meta, *inputs, MAX_STEPS, until_all_stopped=True)
    assert walks.nodes.device == meta and walks.nodes.shape == (MAX_STEPS + 1, len(chunk))
    assert walks.log_probs.shape[:2] == (MAX_STEPS, len(chunk))


def test_on_device_is_greedy_with_float32_weights_only(vocab, world, store, episodes):
    model = agent(vocab)
    for mode, cfg in (
        ("progress", model.cfg),
        ("beam", model.cfg),
        ("greedy", model.cfg.replace(weight_precision="int8")),
    ):
        with pytest.raises(ValueError, match="on the device decodes greedy with float32 weights"):
            run_inference(model, vocab, world, store.get, episodes[:2], mode, cfg, on_device=True)


def test_a_world_without_edges_and_a_panorama_of_the_wrong_width(vocab):
    solo = World({"solo": Scan.from_records("solo", make_records({"v": (0.0, 0.0, 0.0)}, []))})
    episode = InstructionEpisode("1_0", 1, "solo", ("v",), 0.0, 0.0, "walk ahead")
    model = agent(vocab)

    def features(width: int):
        return lambda scan, viewpoint: np.ones((36, width), dtype=np.float32)

    for on_device in (False, True):  # STOP is the only action
        result = run_inference(
            model, vocab, solo, features(VIEW_DIM), [episode], "greedy", model.cfg, on_device=on_device
        )
        assert result.episodes[0].final == [("v", 0.0, 0.0)] and result.episodes[0].records[0]["event"] == "stop"
    star = World({"star": make_scan("star")})
    wide = InstructionEpisode("2_0", 2, "star", ("c", "n"), 0.0, 2.0, "walk ahead")
    with pytest.raises(ValueError, match=r"scan 'star', viewpoint '\w+': view features have shape \(36, 17\)"):
        run_inference(model, vocab, star, features(VIEW_DIM + 1), [wide], "greedy", model.cfg, on_device=True)
    both = World({"solo": solo["solo"], "star": star["star"]})

    def narrow_star(scan: str, viewpoint: str) -> np.ndarray:
        return np.ones((36, VIEW_DIM + (scan == "star")), dtype=np.float32)

    tables = DeviceWorld(both, narrow_star, VIEW_DIM, torch.device("cpu"))
    with pytest.raises(ValueError, match="scan 'star'"):
        tables.register(["solo", "star"])
    assert not tables.offsets and len(tables) == 0  # a refused registration leaves nothing behind
    tables.register(["solo"])
    assert tables.offsets == {"solo": 0} and len(tables.tensors()["neighbours"]) == 1  # the padding row


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_on_a_gpu_the_step_loop_never_synchronises_and_walks_as_the_host_decoder(vocab, world, store, episodes):
    model = agent(vocab).cuda()
    decoder = WorldDecoder(model, vocab, world, store.get, model.cfg)
    chunk = episodes[:8]
    with torch.no_grad():
        encoded, _, world_on_gpu = decoder.device_inputs(chunk)
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")  # a synchronising call raises
        try:
            device_greedy.walk_greedy(model, encoded, *world_on_gpu, MAX_STEPS)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    host = run_inference(model, vocab, world, store.get, episodes, "greedy", model.cfg, on_device=False)
    device = run_inference(model, vocab, world, store.get, episodes, "greedy", model.cfg)  # the default on cuda
    for a, b in zip(host.episodes, device.episodes, strict=True):
        assert (a.final, a.leaderboard, a.expanded) == (b.final, b.leaderboard, b.expanded)
        assert_same_records(a.records, b.records)
