"""The folded inference path: table steps equal tensor steps, and the per-viewpoint cache."""

from __future__ import annotations

import pytest
import torch
from test_agent_model import VOCAB, make_batch, run_steps, tiny

from selfmon_ros.agent import folded
from selfmon_ros.agent.model import CandidateTable, SelfMonitoringAgent


@pytest.mark.parametrize(
    ("arch", "monitor", "attention"),
    [
        ("selfmon", True, "absolute"),
        ("selfmon", True, "relative"),
        ("selfmon", False, "absolute"),
        ("follower", True, "absolute"),
    ],
)
def test_candidate_table_steps_equal_tensor_steps(arch: str, monitor: bool, attention: str) -> None:
    torch.manual_seed(9)
    cfg = tiny(arch=arch, progress_monitor=monitor, monitor_attention=attention)
    model = SelfMonitoringAgent(cfg, VOCAB).eval()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[5, 2, 1], lengths=[6, 3, 1])
    with torch.no_grad():
        plain = run_steps(model, tokens, lengths, features, mask, steps=4, use_table=False)
        tabled = run_steps(model, tokens, lengths, features, mask, steps=4, use_table=True)
        both = run_steps(model, tokens, lengths, features, mask, steps=4, use_table=True, fold_instructions=True)
    for a, b in [*zip(plain, tabled, strict=False), *zip(plain, both, strict=False)]:
        assert torch.equal(torch.isneginf(a.logits), torch.isneginf(b.logits))
        assert torch.allclose(a.logits[mask], b.logits[mask], atol=1e-5)
        assert torch.allclose(a.state.h, b.state.h, atol=1e-6) and torch.allclose(a.state.c, b.state.c, atol=1e-6)
        assert torch.allclose(a.visual_attention, b.visual_attention, atol=1e-6)
        assert (a.progress is None) == (b.progress is None)
        if a.progress is not None:
            assert torch.allclose(a.progress, b.progress, atol=1e-6)
        assert torch.allclose(a.text_attention, b.text_attention, atol=1e-6)
    model.train()
    with pytest.raises(RuntimeError, match="eval"):
        folded.candidate_table(model, model.project(features, mask))
    with pytest.raises(RuntimeError, match="eval"):
        folded.fold_instructions(model, model.encode(tokens, lengths))


def test_projection_cache_reuses_tables_and_notices_weight_changes() -> None:
    torch.manual_seed(10)
    model = SelfMonitoringAgent(tiny(), VOCAB).eval()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[4, 2], lengths=[3, 3])
    cache = folded.ProjectionCache(model)  # tables from the second visit on
    first = cache.lookup(["vp_a", "vp_b"], features, mask)
    assert isinstance(first, torch.Tensor) and torch.equal(first, model.project(features, mask))
    assert (cache.misses, cache.hits, len(cache), cache.tables_built) == (2, 0, 2, 0)
    again = cache.lookup(["vp_b", "vp_a"], features[[1, 0]], mask[[1, 0]])
    assert isinstance(again, CandidateTable) and (cache.misses, cache.hits, cache.tables_built) == (2, 2, 2)
    direct = folded.candidate_table(model, model.project(features, mask))
    for field in range(len(CandidateTable._fields)):
        assert torch.allclose(again[field][[1, 0]], direct[field], atol=1e-6)
    assert (again.projected[0, 2:] == 0).all()  # vp_b has 2 actions; padded to the batch's 4
    single = cache.lookup(["vp_b"], features[1:, :2], mask[1:, :2])
    assert isinstance(single, CandidateTable) and single.projected.shape == (1, 2, 10)
    # a key new to the batch sends the whole batch down the tensor path
    mixed = cache.lookup(["vp_a", "vp_c"], features, mask)
    assert isinstance(mixed, torch.Tensor) and cache.misses == 3
    with torch.no_grad():
        model.action_query.weight.mul_(2.0)
    cache.lookup(["vp_a"], features[:1], mask[:1])
    assert len(cache) == 1 and cache.misses == 4
    model.train()
    model.project(features, mask)  # a training forward moves the batch-norm statistics
    model.eval()
    cache.lookup(["vp_a"], features[:1], mask[:1])
    assert cache.misses == 5
    eager = folded.ProjectionCache(model, table_after=1, max_entries=2)
    assert isinstance(eager.lookup(["vp_a"], features[:1], mask[:1]), CandidateTable)
    eager.lookup(["vp_b", "vp_a"], features, mask)
    eager.lookup(["vp_c"], features[:1], mask[:1])  # evicts the least recently used, vp_b
    assert len(eager) == 2 and eager.misses == 3
    eager.lookup(["vp_a"], features[:1], mask[:1])
    eager.lookup(["vp_b"], features[1:], mask[1:])
    assert eager.misses == 4
    never = folded.ProjectionCache(model, table_after=None)  # beam search: g(v) only, exactly the model's
    for _ in range(3):
        plain = never.lookup(["vp_b", "vp_a"], features[[1, 0]], mask[[1, 0]])
        assert isinstance(plain, torch.Tensor) and torch.equal(plain, model.project(features[[1, 0]], mask[[1, 0]]))
    assert never.tables_built == 0 and never.hits == 4
    model.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        cache.lookup(["vp_a"], features[:1], mask[:1])


def test_rows_of_several_lengths_stack_zero_padded() -> None:
    rows = [torch.randn(n, 3) for n in (2, 4, 1)]
    stacked = folded._stack_rows(rows, width=5)
    assert stacked.shape == (3, 5, 3)
    for row, tensor in zip(stacked, rows, strict=True):
        assert torch.equal(row[: len(tensor)], tensor) and (row[len(tensor) :] == 0).all()
    assert folded._stack_rows(rows[1:2], width=4).data_ptr() == rows[1].data_ptr()  # one full row: no copy


def test_cached_decoding_equals_plain_decoding() -> None:
    """Greedy decoding through the cache (tensor steps, then table steps) = plain steps."""
    torch.manual_seed(13)
    model = SelfMonitoringAgent(tiny(), VOCAB).eval()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[5, 3], lengths=[6, 2])
    cache = folded.ProjectionCache(model)
    with torch.no_grad():
        plain = run_steps(model, tokens, lengths, features, mask, steps=3, use_table=False)
        encoded = folded.fold_instructions(model, model.encode(tokens, lengths))
        state = model.initial_state(encoded)
        for reference in plain:
            projected = cache.lookup(["a", "b"], features, mask)
            if isinstance(projected, CandidateTable):
                out = folded.step(model, encoded, state, projected, mask)
            else:
                out = model.step(encoded, state, projected, mask)
            assert torch.allclose(out.logits[mask], reference.logits[mask], atol=1e-5)
            assert torch.allclose(out.progress, reference.progress, atol=1e-6)
            state = model.advance(out, projected, mask.sum(1) - 1)
    assert cache.tables_built == 2 and cache.hits == 4


def test_model_step_refuses_a_table() -> None:
    model = SelfMonitoringAgent(tiny(), VOCAB).eval()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[3], lengths=[4])
    with torch.no_grad():
        encoded = model.encode(tokens, lengths)
        table = folded.candidate_table(model, model.project(features, mask))
        with pytest.raises(TypeError, match="folded.step"):
            model.step(encoded, model.initial_state(encoded), table, mask)
        with pytest.raises(ValueError, match="action_mask must be"):
            folded.step(model, encoded, model.initial_state(encoded), table, mask[:, :2])


def _cached_walk(model: SelfMonitoringAgent, tokens, lengths, features, mask, precision: str, steps: int = 4) -> list:
    """Steps through a ProjectionCache of ``precision`` on fixed candidates, always taking the last real one."""
    cache = folded.ProjectionCache(model, precision=precision)
    encoded = cache.encode(tokens, lengths)
    state = model.initial_state(encoded)
    outputs = []
    for _ in range(steps):
        projected = cache.lookup(["a", "b", "c"], features, mask)
        if isinstance(projected, CandidateTable):
            out = folded.step(model, encoded, state, projected, mask, precision)
        else:
            out = model.step(encoded, state, projected, mask)
        outputs.append((out, projected))
        state = model.advance(out, projected, mask.sum(1) - 1)
    return outputs


@pytest.mark.parametrize(("precision", "tolerance"), [("float16", 2e-3), ("int8", 6e-2)])
@pytest.mark.parametrize(
    ("arch", "monitor", "vision"), [("selfmon", True, True), ("selfmon", True, False), ("follower", False, True)]
)
def test_low_precision_weights_stay_close_to_float32(
    precision: str, tolerance: float, arch: str, monitor: bool, vision: bool
) -> None:
    """Rounded weights (g's batch norms folded in, the encoder packed) give float32's outputs to within rounding."""
    torch.manual_seed(21)
    cfg = tiny(arch=arch, progress_monitor=monitor, use_vision=vision, hidden=32, projected=24)
    model = SelfMonitoringAgent(cfg, VOCAB)
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[5, 3, 2], lengths=[7, 4, 2])
    with torch.no_grad():
        model.train()
        for _ in range(3):  # batch-norm statistics away from their initial 0 / 1
            model.project(features * 3 + 1, mask)
        for norm in (model.project_features[0], model.project_features[2]):  # and affine parts away from 1 / 0
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.uniform_(-0.5, 0.5)
        model.eval()
        reference = _cached_walk(model, tokens, lengths, features, mask, "float32")
        rounded = _cached_walk(model, tokens, lengths, features, mask, precision)
        direct = folded.project(model, features, mask, precision)
    assert all(isinstance(projected, CandidateTable) for _, projected in rounded)  # a table at first sight
    g = reference[0][1]
    assert (direct[~mask] == 0).all()
    assert (direct - g).abs().max() <= tolerance * g.abs().max()
    assert not torch.equal(reference[0][0].logits, rounded[0][0].logits)  # the rounded weights were used
    assert precision in model._folded[1]
    for (a, _), (b, _) in zip(reference, rounded, strict=True):
        scale = a.logits[mask].abs().max()
        assert torch.equal(torch.isneginf(a.logits), torch.isneginf(b.logits))
        assert (a.logits[mask] - b.logits[mask]).abs().max() <= tolerance * scale
        assert (a.state.h - b.state.h).abs().max() <= tolerance
        if a.progress is not None:
            assert (a.progress - b.progress).abs().max() <= tolerance


def test_weight_precision_is_checked() -> None:
    model = SelfMonitoringAgent(tiny(), VOCAB).eval()
    with pytest.raises(ValueError, match="weight precision must be one of"):
        folded.ProjectionCache(model, precision="bfloat16")
    with pytest.raises(ValueError, match="weight precision must be one of"):
        folded.WeightProduct(torch.zeros(3, 2), "int4")
    elsewhere = SelfMonitoringAgent(tiny(), VOCAB).to("meta")
    with pytest.raises(ValueError, match="weight precision int8 is for CPU inference; the model is on meta"):
        folded.ProjectionCache(elsewhere, precision="int8")
    folded.ProjectionCache(elsewhere)  # float32 runs anywhere
    x, w = torch.randn(4, 3), torch.randn(3, 2)
    assert torch.equal(folded.WeightProduct(w)(x), x @ w)  # float32 is the plain product, bit for bit
