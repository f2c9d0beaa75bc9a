"""The agent model: shapes, masking, the progress monitor's formula, losses, ablations (table steps: test_folded)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from graph_sim import formats
from graph_sim.env import BatchEnv, Observation
from graph_sim.features import FeatureStore
from graph_sim.panorama import ORIENTATION_DIM
from graph_sim.synthetic.generate import SyntheticConfig, generate
from graph_sim.world import World
from selfmon_ros.agent import folded
from selfmon_ros.agent.batching import collate_candidates, collate_feature_arrays, encode_instructions, pad_rows
from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.model import (
    DecoderState,
    Encoded,
    SelfMonitoringAgent,
    StepOutput,
    combine_losses,
    loss_terms,
    masked_softmax,
)
from selfmon_ros.agent.vocab import EOS_ID, Vocabulary

VOCAB = 40
TINY = dict(word_embedding=8, hidden=12, projected=10, feature_dim=ORIENTATION_DIM + 6, max_words=9)


def tiny(**overrides) -> AgentConfig:
    return AgentConfig.preset("compact", **{**TINY, **overrides})


def make_batch(cfg: AgentConfig, counts: list[int], lengths: list[int], seed: int = 0):
    """Random tokens/features; ``counts`` = actions (STOP + candidates) per row."""
    gen = torch.Generator().manual_seed(seed)
    B, width, L = len(counts), max(counts), max(lengths)
    tokens = torch.randint(3, VOCAB, (B, L), generator=gen)
    lengths_t = torch.tensor(lengths)
    tokens[torch.arange(L)[None, :] >= lengths_t[:, None]] = 0
    features = torch.randn(B, width, cfg.feature_dim, generator=gen)
    features[:, 0] = 0.0  # STOP row
    mask = torch.arange(width)[None, :] < torch.tensor(counts)[:, None]
    features[~mask] = 0.0
    return tokens, lengths_t, features, mask


def run_steps(
    model: SelfMonitoringAgent,
    tokens,
    lengths,
    features,
    mask,
    steps: int,
    use_table: bool,
    fold_instructions: bool = False,
):
    """Decode ``steps`` steps on fixed candidates, always taking the last real candidate.

    ``use_table``: step from a candidate table (``folded.step``), else from g(v) (``model.step``).
    """
    encoded = model.encode(tokens, lengths)
    if fold_instructions:
        encoded = folded.fold_instructions(model, encoded)
    state = model.initial_state(encoded)
    projected = model.project(features, mask)
    if use_table:
        projected = folded.candidate_table(model, projected)
    chosen = mask.sum(1) - 1
    outputs = []
    for _ in range(steps):
        if use_table:
            out = folded.step(model, encoded, state, projected, mask)
        else:
            out = model.step(encoded, state, projected, mask)
        outputs.append(out)
        state = model.advance(out, projected, chosen)
    return outputs


# ---------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("preset", ["paper", "compact"])
def test_step_shapes_for_both_presets(preset: str) -> None:
    torch.manual_seed(0)
    cfg = AgentConfig.preset(preset)
    model = SelfMonitoringAgent(cfg, VOCAB)
    tokens, lengths, features, mask = make_batch(cfg, counts=[4, 2], lengths=[7, 3])
    encoded = model.encode(tokens, lengths)
    assert encoded.context.shape == (2, 7, cfg.hidden) and encoded.mask.tolist()[1] == [True] * 3 + [False] * 4
    state = model.initial_state(encoded)
    assert state.prev_action.shape == (2, cfg.projected) and not state.prev_action.any()
    projected = model.project(features, mask)
    assert projected.shape == (2, 4, cfg.projected)
    out = model.step(encoded, state, projected, mask)
    assert out.logits.shape == (2, 4) and out.progress.shape == (2,)
    assert out.text_attention.shape == (2, 7) and out.visual_attention.shape == (2, 4)
    assert out.state.h.shape == out.state.c.shape == (2, cfg.hidden)
    assert bool(((out.progress > -1) & (out.progress < 1)).all())
    nxt = model.advance(out, projected, torch.tensor([3, 1]))
    assert torch.equal(nxt.prev_action[0], projected[0, 3]) and torch.equal(nxt.prev_action[1], projected[1, 1])


def test_paper_parameter_shapes_exactly() -> None:
    """Shapes as the supplement writes them, (in, out): nn.Linear stores (out, in)."""
    model = SelfMonitoringAgent(AgentConfig.preset("paper"), VOCAB)
    as_in_out = lambda linear: tuple(linear.weight.t().shape)  # noqa: E731
    assert as_in_out(model.text_query) == (512, 512)  # W_x
    assert as_in_out(model.visual_query) == (512, 1024)  # W_v
    assert as_in_out(model.action_query) == (1024, 1024)  # W_a
    assert as_in_out(model.progress_gate) == (1536, 512)  # W_h
    assert as_in_out(model.progress_head) == (592, 1)  # W_pm
    bn_in, fc, bn_out, dropout, relu = model.project_features
    assert as_in_out(fc) == (2176, 1024) and bn_in.num_features == 2176 and bn_out.num_features == 1024
    assert isinstance(dropout, torch.nn.Dropout) and dropout.p == 0.5 and isinstance(relu, torch.nn.ReLU)
    assert model.embedding.weight.shape == (VOCAB, 256)
    assert (model.encoder.input_size, model.encoder.hidden_size) == (256, 512)
    assert (model.decoder_cell.input_size, model.decoder_cell.hidden_size) == (512 + 2 * 1024, 512)
    assert model.text_query.bias is None and model.visual_query.bias is None and model.action_query.bias is None


# ---------------------------------------------------------------------------- masking


@pytest.mark.parametrize("arch", ["selfmon", "follower"])
def test_padded_candidates_can_never_be_chosen(arch: str) -> None:
    torch.manual_seed(1)
    cfg = tiny(arch=arch)
    model = SelfMonitoringAgent(cfg, VOCAB)
    tokens, lengths, features, mask = make_batch(cfg, counts=[6, 2, 1], lengths=[5, 5, 2])
    features[~mask] = 1e6  # garbage in padded slots must not matter
    features[0, 1:] *= 1e3  # and huge real features must not break the masking
    for training in (True, False):
        model.train(training)
        encoded = model.encode(tokens, lengths)
        state = model.initial_state(encoded)
        for projected in (model.project(features, mask), model.project(features)):  # with and without the mask
            out = model.step(encoded, state, projected, mask)
            assert torch.isneginf(out.logits[~mask]).all()
            assert torch.isfinite(out.logits[mask]).all()
            assert (out.logits.argmax(1) < mask.sum(1)).all()
            samples = torch.distributions.Categorical(logits=out.logits).sample((2000,))
            assert (samples < mask.sum(1)).all()
            # visual attention: only over real candidates, never STOP or padding
            visual_mask = mask.clone()
            visual_mask[:, 0] = False
            assert (out.visual_attention[~visual_mask] == 0).all()
            assert torch.allclose(out.visual_attention[:2].sum(1), torch.ones(2))
            assert out.visual_attention[2].sum() == 0  # a row with only STOP attends to nothing
            assert torch.isfinite(out.state.h).all()


def test_stop_is_always_selectable_and_padding_projects_to_zero() -> None:
    torch.manual_seed(2)
    cfg = tiny()
    model = SelfMonitoringAgent(cfg, VOCAB)
    tokens, lengths, features, mask = make_batch(cfg, counts=[3, 2], lengths=[4, 4])
    encoded = model.encode(tokens, lengths)
    projected = model.project(features, mask)
    assert (projected[~mask] == 0).all() and (projected[mask].abs().sum(1) > 0).all()
    no_stop = mask.clone()
    no_stop[:, 0] = False
    out = model.step(encoded, model.initial_state(encoded), projected, no_stop)
    assert torch.isfinite(out.logits[:, 0]).all()
    with pytest.raises(ValueError, match="action_mask must be"):
        model.step(encoded, model.initial_state(encoded), projected, mask[:, :2])


def test_projecting_the_real_rows_by_index_is_projecting_them_by_mask() -> None:
    """Training projects the rows the host counted (no boolean indexing on the device): same values,
    batch-norm statistics and gradients."""
    torch.manual_seed(4)
    cfg = tiny(feature_dropout=0.0)
    _, _, features, mask = make_batch(cfg, counts=[3, 1, 4], lengths=[4, 4, 4])
    results = []
    for real_rows in (None, mask.flatten().nonzero().squeeze(1)):
        torch.manual_seed(5)
        model = SelfMonitoringAgent(cfg, VOCAB).train()
        leaf = features.clone().requires_grad_(True)
        projected = model.project(leaf, mask, real_rows)
        (projected * torch.arange(projected.numel()).view_as(projected)).sum().backward()
        stats = [model.project_features[k].running_mean.clone() for k in (0, 2)]
        results.append((projected.detach(), leaf.grad, model.project_features[1].weight.grad, *stats))
    for by_mask, by_index in zip(*results, strict=True):
        assert torch.equal(by_mask, by_index)


def test_text_attention_ignores_padded_words() -> None:
    torch.manual_seed(3)
    cfg = tiny(encoder_dropout=0.0)
    model = SelfMonitoringAgent(cfg, VOCAB).eval()
    tokens, lengths, features, mask = make_batch(cfg, counts=[3, 3], lengths=[6, 2])
    out = run_steps(model, tokens, lengths, features, mask, steps=2, use_table=False)[-1]
    assert (out.text_attention[1, 2:] == 0).all() and (out.text_attention[1, :2] > 0).all()
    assert torch.allclose(out.text_attention.sum(1), torch.ones(2))
    # the padded row decodes exactly as it does alone, whatever sits in its padding
    alone = run_steps(model, tokens[1:, :2], lengths[1:], features[1:], mask[1:], steps=2, use_table=False)[-1]
    tokens[1, 2:] = 7
    garbage = run_steps(model, tokens, lengths, features, mask, steps=2, use_table=False)[-1]
    for other, row in ((alone, 0), (garbage, 1)):
        assert torch.allclose(out.logits[1, :3], other.logits[row, :3], atol=1e-6)
        assert torch.allclose(out.progress[1], other.progress[row], atol=1e-6)


def test_loop_encoder_equals_packed_lstm() -> None:
    """The CPU-training encoder loop gives the packed nn.LSTM's outputs, states and gradients."""
    torch.manual_seed(14)
    model = SelfMonitoringAgent(tiny(encoder_dropout=0.0), VOCAB).train()
    tokens, lengths, *_ = make_batch(model.cfg, counts=[1, 1, 1, 1], lengths=[2, 7, 5, 2])  # unsorted, a tie
    results = []
    for use_loop in (True, False):
        model.zero_grad()
        embedded = model.embedding(tokens)
        if use_loop:
            context, h, c = model._encode_loop(embedded, lengths)
        else:
            packed = pack_padded_sequence(embedded, lengths, batch_first=True, enforce_sorted=False)
            out, (h_n, c_n) = model.encoder(packed)
            context, h, c = (
                pad_packed_sequence(out, batch_first=True, total_length=tokens.shape[1])[0],
                h_n[-1],
                c_n[-1],
            )
        (context.sum() + (h * 2).sum() + (c * 3).sum()).backward()
        results.append((context, h, c, [p.grad.clone() for p in model.encoder.parameters()]))
    (ctx_a, h_a, c_a, g_a), (ctx_b, h_b, c_b, g_b) = results
    assert torch.allclose(ctx_a, ctx_b, atol=1e-6) and (ctx_a[0, 2:] == 0).all() and (ctx_a[2, 5:] == 0).all()
    assert torch.allclose(h_a, h_b, atol=1e-6) and torch.allclose(c_a, c_b, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(g_a, g_b, strict=False))
    # encode() picks the loop under autograd on CPU and the packed call otherwise; same numbers
    with_grad = model.encode(tokens, lengths)
    with torch.no_grad():
        without = model.encode(tokens, lengths)
    assert torch.allclose(with_grad.context, without.context, atol=1e-6)
    assert torch.allclose(with_grad.c, without.c, atol=1e-6) and torch.allclose(with_grad.h, without.h, atol=1e-6)


def test_masked_softmax_handles_empty_rows_and_huge_masked_scores() -> None:
    scores = torch.tensor([[1.0, float("inf"), 2.0], [float("nan"), 0.0, 0.0]])
    mask = torch.tensor([[True, False, True], [False, False, False]])
    weights = masked_softmax(scores, mask)
    expected = torch.softmax(torch.tensor([1.0, 2.0]), 0)
    assert torch.allclose(weights[0, [0, 2]], expected) and weights[0, 1] == 0
    assert (weights[1] == 0).all()


# ---------------------------------------------------------------------------- progress monitor


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_progress_monitor_matches_hand_computation() -> None:
    """H = P = 2, max_words = 3, two real words and one padded; weights set by hand."""
    cfg = AgentConfig.preset(
        "compact", word_embedding=2, hidden=2, projected=2, feature_dim=ORIENTATION_DIM + 2, max_words=3
    )
    model = SelfMonitoringAgent(cfg, VOCAB).eval()
    with torch.no_grad():
        model.text_query.weight.copy_(torch.eye(2))  # W_x = I
        model.visual_query.weight.copy_(torch.eye(2))  # W_v = I
        model.decoder_cell.weight_ih.zero_()
        model.decoder_cell.weight_hh.zero_()
        model.decoder_cell.bias_hh.zero_()
        # gate order i, f, g, o (two units each)
        model.decoder_cell.bias_ih.copy_(torch.tensor([0.5, -0.5, 1.0, 0.0, 0.2, -0.3, 0.0, 1.0]))
        model.progress_gate.weight.copy_(torch.tensor([[0.1, 0.2, 0.3, -0.4], [-0.2, 0.5, 0.1, 0.1]]))
        model.progress_gate.bias.copy_(torch.tensor([0.05, -0.1]))
        model.progress_head.weight.copy_(torch.tensor([[0.3, -0.2, 0.7, 0.4, -0.6]]))
        model.progress_head.bias.copy_(torch.tensor([0.1]))

    x = [[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]  # encoder outputs; word 2 is padding
    h_prev, c_prev = [0.5, -0.25], [0.1, 0.2]
    g = [[0.3, 0.1], [1.0, 0.0], [0.0, 2.0]]  # g(v) of STOP, candidate 1, candidate 2
    encoded = Encoded(torch.tensor([x]), torch.tensor([[True, True, False]]), torch.zeros(1, 2), torch.zeros(1, 2))
    state = DecoderState(torch.tensor([h_prev]), torch.tensor([c_prev]), torch.zeros(1, 2))
    projected = torch.tensor([g])
    mask = torch.ones(1, 3, dtype=torch.bool)

    # textual attention: z_l = (W_x h)^T (x_l + PE(l)), PE(l) = [sin l, cos l] for H = 2
    z = [sum(h_prev[i] * (x[pos][i] + [math.sin(pos), math.cos(pos)][i]) for i in range(2)) for pos in range(2)]
    alpha = [math.exp(v) / sum(math.exp(u) for u in z) for v in z] + [0.0]
    # visual attention over candidates 1, 2 (not STOP): y_k = h . g_k
    y = [sum(h_prev[i] * g[k][i] for i in range(2)) for k in (1, 2)]
    beta = [math.exp(v) / sum(math.exp(u) for u in y) for v in y]
    v_hat = [beta[0] * g[1][i] + beta[1] * g[2][i] for i in range(2)]
    # LSTM with zero weights: gates are the biases
    b = [0.5, -0.5, 1.0, 0.0, 0.2, -0.3, 0.0, 1.0]
    c_t = [sigmoid(b[2 + i]) * c_prev[i] + sigmoid(b[i]) * math.tanh(b[4 + i]) for i in range(2)]
    w_h = [[0.1, 0.2, 0.3, -0.4], [-0.2, 0.5, 0.1, 0.1]]
    gate_in = h_prev + v_hat
    h_pm = [
        sigmoid(sum(w_h[j][i] * gate_in[i] for i in range(4)) + [0.05, -0.1][j]) * math.tanh(c_t[j]) for j in range(2)
    ]
    w_pm = [0.3, -0.2, 0.7, 0.4, -0.6]
    p_pm = math.tanh(sum(w * v for w, v in zip(w_pm, alpha + h_pm, strict=False)) + 0.1)

    with torch.no_grad():
        table = folded.candidate_table(model, projected)
        for out in (model.step(encoded, state, projected, mask), folded.step(model, encoded, state, table, mask)):
            assert out.progress.item() == pytest.approx(p_pm, abs=1e-6)
            assert out.text_attention[0].tolist() == pytest.approx(alpha, abs=1e-6)
            assert out.visual_attention[0].tolist() == pytest.approx([0.0] + beta, abs=1e-6)
            assert out.state.c[0].tolist() == pytest.approx(c_t, abs=1e-6)


# ---------------------------------------------------------------------------- losses


def test_loss_terms_and_combination() -> None:
    logits = torch.tensor([[1.0, 2.0, -math.inf], [0.5, -math.inf, -math.inf], [3.0, 0.0, 1.0]])
    progress = torch.tensor([0.2, -0.5, 0.9])
    out_state = DecoderState(torch.zeros(3, 1), torch.zeros(3, 1), torch.zeros(3, 1))
    output = StepOutput(logits, progress, torch.zeros(3, 1), torch.zeros(3, 3), out_state)
    target = torch.tensor([1, 0, 2])
    target_progress = torch.tensor([1.0, 0.0, 0.5])
    active = torch.tensor([True, True, False])
    terms = loss_terms(output, target, target_progress, active)
    ce0 = -(2.0 - math.log(math.exp(1.0) + math.exp(2.0)))
    ce1 = 0.0  # a single valid action
    assert terms.cross_entropy.item() == pytest.approx(ce0 + ce1, abs=1e-6)
    assert terms.progress_mse.item() == pytest.approx(0.8**2 + 0.5**2, abs=1e-6)
    assert terms.count.item() == 2
    total = combine_losses([terms, terms], loss_lambda=0.3)
    assert total.item() == pytest.approx(0.3 * (ce0 + ce1) / 2 + 0.7 * (0.8**2 + 0.5**2) / 2, abs=1e-6)
    with pytest.raises(ValueError, match="padded"):
        loss_terms(output, torch.tensor([2, 0, 0]), target_progress, active)
    no_monitor = output._replace(progress=None)
    assert loss_terms(no_monitor, target, target_progress, active).progress_mse.item() == 0.0


# ---------------------------------------------------------------------------- ablations


def test_use_vision_zeroes_only_the_view_part() -> None:
    torch.manual_seed(4)
    cfg = tiny(use_vision=False)
    model = SelfMonitoringAgent(cfg, VOCAB).eval()
    _, _, features, mask = make_batch(cfg, counts=[4], lengths=[3])
    other_views = features.clone()
    other_views[..., : cfg.view_dim] = torch.randn_like(other_views[..., : cfg.view_dim])
    assert torch.equal(model.project(features, mask), model.project(other_views, mask))
    other_orientation = features.clone()
    other_orientation[:, 1:, cfg.view_dim :] += 1.0
    assert not torch.allclose(model.project(features, mask)[:, 1:], model.project(other_orientation, mask)[:, 1:])
    seeing = SelfMonitoringAgent(tiny(), VOCAB).eval()
    assert not torch.equal(seeing.project(features, mask), seeing.project(other_views, mask))
    # the collator's switch does the same on the numpy side
    array = np.ones((3, cfg.feature_dim), dtype=np.float32)
    blind, _ = collate_feature_arrays([array], cfg.feature_dim, use_vision=False)
    assert (blind[0, :, : cfg.view_dim] == 0).all() and (blind[0, :, cfg.view_dim :] == 1).all()


def test_use_language_false_ignores_the_instruction() -> None:
    torch.manual_seed(5)
    model = SelfMonitoringAgent(tiny(use_language=False), VOCAB).eval()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[3, 3], lengths=[6, 4])
    encoded = model.encode(tokens, lengths)
    assert encoded.context.shape[1] == 1 and encoded.mask.all()
    a = run_steps(model, tokens, lengths, features, mask, steps=2, use_table=False)[-1]
    b = run_steps(model, torch.randint(3, VOCAB, (2, 9)), torch.tensor([9, 1]), features, mask, 2, False)[-1]
    assert torch.equal(a.logits, b.logits) and torch.equal(a.text_attention, torch.ones(2, 1))


def test_progress_monitor_switch_and_follower_arch() -> None:
    torch.manual_seed(6)
    for cfg in (tiny(progress_monitor=False), tiny(arch="follower")):
        model = SelfMonitoringAgent(cfg, VOCAB)
        assert model.progress_gate is None and model.progress_head is None
        assert not any(name.startswith("progress") for name, _ in model.named_parameters())
        tokens, lengths, features, mask = make_batch(cfg, counts=[4, 3], lengths=[5, 2])
        outputs = run_steps(model, tokens, lengths, features, mask, steps=3, use_table=False)
        assert all(o.progress is None for o in outputs)
        assert outputs[-1].logits.shape == (2, 4) and torch.isneginf(outputs[-1].logits[1, 3])
        terms = [
            loss_terms(o, torch.zeros(2, dtype=torch.long), torch.zeros(2), torch.ones(2, dtype=torch.bool))
            for o in outputs
        ]
        combine_losses(terms, cfg.loss_lambda).backward()
        grads = {name: p.grad for name, p in model.named_parameters()}
        missing = [name for name, grad in grads.items() if grad is None or not grad.abs().sum() > 0]
        assert missing == []
    follower = SelfMonitoringAgent(tiny(arch="follower"), VOCAB)
    assert tuple(follower.decoder_cell.weight_ih.shape) == (4 * 12, 2 * 10)  # input [v^, a_{t-1}]
    assert tuple(follower.action_query.weight.t().shape) == (12, 10) and follower.attention_out is not None


def test_every_selfmon_parameter_gets_a_gradient() -> None:
    torch.manual_seed(7)
    model = SelfMonitoringAgent(tiny(), VOCAB).train()
    tokens, lengths, features, mask = make_batch(model.cfg, counts=[4, 3, 2], lengths=[5, 2, 3])
    outputs = run_steps(model, tokens, lengths, features, mask, steps=3, use_table=False)
    active = torch.ones(3, dtype=torch.bool)
    terms = [loss_terms(o, torch.ones(3, dtype=torch.long), torch.full((3,), 0.5), active) for o in outputs]
    combine_losses(terms, 0.5).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_batch_norm_statistics_ignore_padding() -> None:
    torch.manual_seed(8)
    model = SelfMonitoringAgent(tiny(feature_dropout=0.0), VOCAB).train()
    _, _, features, mask = make_batch(model.cfg, counts=[5, 2, 3], lengths=[1, 1, 1])
    features[~mask] = 50.0
    padded = model.project(features, mask)
    reference = SelfMonitoringAgent(tiny(feature_dropout=0.0), VOCAB).train()
    reference.load_state_dict(model.state_dict())
    # one BN step happened in `model`; redo it on `reference` with only the real rows
    reference.project_features[0].reset_running_stats()
    reference.project_features[2].reset_running_stats()
    real = reference.project_features(features[mask])
    assert torch.allclose(padded[mask], real, atol=1e-6)
    assert torch.allclose(model.project_features[0].running_mean, reference.project_features[0].running_mean)


# ---------------------------------------------------------------------------- g(v) in training, beam rows


def test_folded_batch_norm_training_equals_the_module_chain() -> None:
    """g's training path (first BN folded into the Linear) matches BN -> Linear -> ... to float32 rounding."""
    torch.manual_seed(12)
    model = SelfMonitoringAgent(tiny(feature_dropout=0.0), VOCAB).train()
    reference = SelfMonitoringAgent(tiny(feature_dropout=0.0), VOCAB).train()
    reference.load_state_dict(model.state_dict())
    _, _, features, mask = make_batch(model.cfg, counts=[5, 2, 3], lengths=[1, 1, 1])
    weights = torch.randn(3, 5, model.cfg.projected)
    for _ in range(2):  # twice: running statistics accumulate alike
        model.zero_grad()
        reference.zero_grad()
        ours = model.project(features, mask)
        theirs = torch.zeros_like(ours)
        theirs[mask] = reference.project_features(features[mask])
        assert torch.allclose(ours, theirs, atol=1e-5)
        (ours * weights).sum().backward()
        (theirs * weights).sum().backward()
        for (name, p), q in zip(model.named_parameters(), reference.parameters(), strict=False):
            if p.grad is not None or q.grad is not None:
                assert torch.allclose(p.grad, q.grad, atol=1e-5, rtol=1e-4), name
        for (name, buffer), other in zip(model.named_buffers(), reference.buffers(), strict=False):
            assert torch.allclose(buffer.float(), other.float(), atol=1e-6), name
    with pytest.raises(ValueError, match="more than one candidate row"):
        model.project(features[:1, :1], mask[:1, :1])


def test_encoded_and_state_select_rows_for_beams() -> None:
    model = SelfMonitoringAgent(tiny(), VOCAB).eval()
    tokens, lengths, *_ = make_batch(model.cfg, counts=[2, 2], lengths=[4, 2])
    encoded = model.encode(tokens, lengths)
    index = torch.tensor([1, 1, 0])
    beams = encoded.select(index)  # beams read their instruction's words in place
    assert beams.context is encoded.context and beams.rows.rows.tolist() == [1, 1, 0]
    copied = beams.materialized()
    assert copied.context.shape[0] == 3 and torch.equal(copied.mask[2], encoded.mask[0])
    assert encoded.select(torch.arange(2)) is encoded
    assert beams.select(torch.tensor([2, 0])).rows.rows.tolist() == [0, 1]
    state = model.initial_state(encoded).select(index)
    assert state.h.shape[0] == 3 and state.prev_action_gates is None
    # Attention over words in place equals attention over copied words.
    query = torch.randn(3, model.cfg.hidden)
    alpha, text = model._text_attention(beams, query)
    copied_alpha, copied_text = model._text_attention(copied, query)
    assert torch.allclose(alpha, copied_alpha, atol=1e-6) and torch.allclose(text, copied_text, atol=1e-6)
    assert (alpha[:2, 2:] == 0).all() and (alpha[2, :4] > 0).all()  # instruction 1 has 2 words, 0 has 4


# ---------------------------------------------------------------------------- batching


def observation(features: np.ndarray) -> Observation:
    return Observation("i0", "walk", "scan", "vp", 0.0, 0.0, 0, [], features, 0, 0.0, 1.0, False)


def test_pad_rows_and_collate_candidates() -> None:
    dim = ORIENTATION_DIM + 2
    rows = [np.full((n, dim), n, dtype=np.float32) for n in (3, 1, 2)]
    features, mask = collate_candidates([observation(r) for r in rows], dim)
    assert features.dtype == torch.float32 and features.shape == (3, 3, dim)
    assert mask.tolist() == [[True, True, True], [True, False, False], [True, True, False]]
    assert (features[0] == 3).all() and (features[1, 0] == 1).all() and (features[1, 1:] == 0).all()
    assert (features[2, :2] == 2).all() and (features[2, 2] == 0).all()
    with pytest.raises(ValueError, match="episode i0 at viewpoint vp"):
        collate_candidates([observation(np.zeros((2, dim + 1), dtype=np.float32))], dim)
    padded, counts = pad_rows([np.arange(3), np.arange(1)], fill=-1)
    assert padded.tolist() == [[0, 1, 2], [0, -1, -1]] and counts.tolist() == [3, 1]


def test_encode_instructions() -> None:
    vocab = Vocabulary.build(["go left", "go right now"])
    tokens, lengths, truncated = encode_instructions(vocab, ["go left", "go right now please", "x"], max_words=4)
    assert tokens.dtype == torch.long and lengths.tolist() == [3, 4, 2] and truncated == 1
    assert tokens[0].tolist() == [vocab.index["go"], vocab.index["left"], EOS_ID, 0]
    assert tokens[1, -1].item() == EOS_ID


# ---------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic")
    generate(out, SyntheticConfig(seed=3, scale=0.05, dim=16, train_paths_per_house=6), progress=False)
    return out


def test_episode_on_the_synthetic_world_trains(tiny_dataset: Path) -> None:
    """Env -> collate -> model, sampling actions for a few steps; the loss backpropagates."""
    torch.manual_seed(11)
    episodes = formats.expand_instructions(formats.load_episodes(tiny_dataset / "R2R_train.json"))[:8]
    world = World.from_connectivity_dir(tiny_dataset / "connectivity", sorted({e.scan for e in episodes}))
    cfg = AgentConfig.preset("compact", feature_dim=16 + ORIENTATION_DIM, hidden=16, projected=16, word_embedding=8)
    vocab = Vocabulary.build([e.instruction for e in episodes])
    model = SelfMonitoringAgent(cfg, len(vocab)).train()
    with FeatureStore(tiny_dataset / "features.tsv") as store:
        env = BatchEnv(world, store.get, max_steps=4)
        obs = env.reset(episodes)
        tokens, lengths, _ = encode_instructions(vocab, [o.instruction for o in obs], cfg.max_words)
        encoded = model.encode(tokens, lengths)
        state = model.initial_state(encoded)
        terms = []
        while not env.done:
            features, mask = collate_candidates(obs, cfg.feature_dim)
            projected = model.project(features, mask)
            out = model.step(encoded, state, projected, mask)
            active = torch.tensor([not o.done for o in obs])
            terms.append(
                loss_terms(
                    out, torch.tensor([o.teacher_action for o in obs]), torch.tensor([o.progress for o in obs]), active
                )
            )
            chosen = torch.distributions.Categorical(logits=out.logits).sample()
            assert (chosen < mask.sum(1)).all()
            state = model.advance(out, projected, chosen)
            obs = env.step(chosen.tolist())
    loss = combine_losses(terms, cfg.loss_lambda)
    loss.backward()
    assert torch.isfinite(loss) and model.project_features[1].weight.grad.abs().sum() > 0


def test_relative_attention_puts_the_end_of_any_instruction_in_the_last_bins() -> None:
    from selfmon_ros.agent.model import relative_attention

    mask = torch.tensor([[True] * 4 + [False] * 4, [True] * 8])
    alpha = torch.zeros(2, 8)
    alpha[0, 3], alpha[1, 7] = 1.0, 1.0  # each on its instruction's last word
    binned = relative_attention(alpha, mask, bins=10)
    assert binned.shape == (2, 10) and torch.allclose(binned.sum(dim=1), torch.ones(2))
    assert binned[0].argmax() == 7 and binned[1].argmax() == 8  # floor(3 * 10 / 4), floor(7 * 10 / 8)
    spread = torch.softmax(torch.randn(2, 8), dim=1) * mask
    spread = spread / spread.sum(dim=1, keepdim=True)
    assert torch.allclose(relative_attention(spread, mask, bins=80).sum(dim=1), torch.ones(2))  # mass kept


def test_the_relative_monitor_reads_lengths_and_passes_its_gradient_to_the_attention() -> None:
    torch.manual_seed(4)
    cfg = tiny(monitor_attention="relative")
    model = SelfMonitoringAgent(cfg, VOCAB).train()
    tokens, lengths, features, mask = make_batch(cfg, counts=[5, 2, 1], lengths=[6, 3, 1])
    outputs = run_steps(model, tokens, lengths, features, mask, steps=3, use_table=False)
    assert all(o.progress is not None and o.progress.shape == (3,) for o in outputs)
    sum(o.progress.sum() for o in outputs).backward()
    assert model.text_query.weight.grad.abs().sum() > 0  # through alpha's bins
    with pytest.raises(ValueError, match="monitor_attention must be one of"):
        tiny(monitor_attention="middle")


def test_with_monitor_gradient_monitor_the_progress_loss_trains_only_the_monitor() -> None:
    torch.manual_seed(5)
    grads = {}
    for gradient in ("shared", "monitor"):
        cfg = tiny(monitor_gradient=gradient)
        torch.manual_seed(5)
        model = SelfMonitoringAgent(cfg, VOCAB).train()
        tokens, lengths, features, mask = make_batch(cfg, counts=[5, 2, 1], lengths=[6, 3, 1])
        torch.manual_seed(6)
        outputs = run_steps(model, tokens, lengths, features, mask, steps=3, use_table=False)
        sum(o.progress.sum() for o in outputs).backward()
        grads[gradient] = {n: p.grad for n, p in model.named_parameters()}
    monitor_layers = ("progress_gate", "progress_head")
    shared, detached = grads["shared"], grads["monitor"]
    assert shared["text_query.weight"].abs().sum() > 0 and shared["decoder_cell.weight_ih"].abs().sum() > 0
    for name, grad in detached.items():
        if name.startswith(monitor_layers):
            assert grad is not None and grad.abs().sum() > 0, name
            torch.testing.assert_close(grad, shared[name])  # the same forward pass, the same monitor gradient
        else:
            assert grad is None or not grad.abs().any(), name
    with pytest.raises(ValueError, match="monitor_gradient must be one of"):
        tiny(monitor_gradient="half")
    with pytest.raises(ValueError, match="progress_radius must be >= 0"):
        tiny(progress_radius=-1.0)
