"""The inference-only fast path of :class:`SelfMonitoringAgent`'s decoder step.

:func:`step` computes what ``model.step`` computes, from a :class:`CandidateTable`
instead of a g(v) tensor. Every product of a candidate's g(v) with a weight matrix --
the visual keys, the LSTM gates of v^ and of a_{t-1}, the action keys and the progress
gate -- is linear in g(v), so :func:`candidate_table` computes it once per viewpoint and
a step only contracts it with the attention weights or with h. Likewise
:func:`fold_instructions` moves W_x and the x^ part of the LSTM input onto the words,
once per instruction. A table step then reads only W_hh and W_h's h part per step
instead of every matrix. :class:`ProjectionCache` keeps g(v) and tables per viewpoint,
so the steps, beams and episodes that reach the same viewpoint share them.

It lives apart from the model because none of it is needed to train or to define the
agent: the weights it folds are detached copies (eval mode only), rebuilt whenever a
weight changes, and a table step must equal a tensor step, which tests check.

The folded weights (and g's layers, batch norms folded in) can also be stored in float16
or int8 (``WEIGHT_PRECISIONS``; fbgemm's packed products, CPU only). At paper dims a step at a
new viewpoint reads ~45 MB of float32 weights, more than this class of CPU keeps in its
last-level cache, so its cost is the read: half or a quarter of the bytes make it
faster, at the price of rounding (int8: ~1-2% relative error per product; what that does
to decisions is measured in the README).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from selfmon_ros.agent.config import FLOAT32, WEIGHT_PRECISIONS
from selfmon_ros.agent.model import (
    CandidateTable,
    DecoderState,
    Encoded,
    SelfMonitoringAgent,
    StepOutput,
    attend_words,
    masked_softmax,
    read_words,
)


class WeightProduct:
    """``x @ weight`` for an (in, out) weight kept in float32, or packed in float16 or int8.

    int8 weights are quantized per output column (symmetric) and inputs per call
    (fbgemm's dynamic quantization, with the reduced range its AVX2 kernels need);
    float16 weights are multiplied with float32 accumulation. Results are float32.
    """

    def __init__(self, weight: Tensor, precision: str = FLOAT32) -> None:
        check_precision(weight.device, precision)
        self.precision = precision
        self.out_features = weight.shape[1]
        self.weight = weight.contiguous() if precision == FLOAT32 else None
        self.packed = None if precision == FLOAT32 else _pack(weight.t().contiguous(), precision)

    def __call__(self, x: Tensor) -> Tensor:
        if self.packed is None:
            return x @ self.weight
        flat = x.reshape(-1, x.shape[-1])
        if self.precision == "int8":
            out = torch.ops.quantized.linear_dynamic(flat, self.packed, True)
        else:
            out = torch.ops.quantized.linear_dynamic_fp16(flat, self.packed)
        return out.view(*x.shape[:-1], self.out_features)


def check_precision(device: torch.device, precision: str) -> None:
    """Raise ValueError unless weights on ``device`` can be kept in ``precision`` (low ones: fbgemm, CPU)."""
    if precision not in WEIGHT_PRECISIONS:
        raise ValueError(f"weight precision must be one of {WEIGHT_PRECISIONS}, got {precision!r}")
    if precision == FLOAT32:
        return
    if device.type != "cpu":
        raise ValueError(f"weight precision {precision} is for CPU inference; the model is on {device}")
    if "fbgemm" not in torch.backends.quantized.supported_engines:
        engines = torch.backends.quantized.supported_engines
        raise ValueError(f"weight precision {precision} needs torch's fbgemm kernels (x86); this torch has {engines}")


def _pack(weight: Tensor, precision: str) -> object:
    """fbgemm's packed form of an (out, in) weight."""
    with warnings.catch_warnings():  # torch marks its quantized tensor constructors as deprecated
        warnings.simplefilter("ignore")
        if precision == "float16":
            return torch.ops.quantized.linear_prepack_fp16(weight, None)
        scales = weight.abs().amax(dim=1).clamp_min(1e-12).double() / 127
        zero_points = torch.zeros(weight.shape[0], dtype=torch.long)
        quantized = torch.quantize_per_channel(weight, scales, zero_points, 0, torch.qint8)
        return torch.ops.quantized.linear_prepack(quantized, None)


class FoldedWeights(NamedTuple):
    """Decoder weights regrouped for :class:`CandidateTable` steps (see ``_folded_weights``)."""

    state_side: WeightProduct  # (H, 4H [+ H])
    candidate_side: WeightProduct  # (P, sum(candidate_widths))
    candidate_widths: tuple[int, ...]  # visual keys, visual values, action gates, action keys
    action_input: WeightProduct  # (P, 4H) W_ih's a_{t-1} part, for states that lack prev_action_gates
    text_input: WeightProduct | None  # (H, 4H) W_ih's x^ part (selfmon)
    lstm_bias: Tensor  # (4H,) b_ih + b_hh
    projection: WeightProduct | None  # (F, P) g's Linear, batch norms folded in (low precisions only)
    projection_bias: Tensor | None  # (P,)
    encoder: nn.Module | None  # the encoder LSTM with packed weights (low precisions only)


def fold_instructions(model: SelfMonitoringAgent, encoded: Encoded) -> Encoded:
    """Precompute an episode's instruction-side products for :class:`CandidateTable` steps.

    Text attention scores are (W_x h)^T k_l = h^T (W_x^T k_l), and the LSTM gates of x^
    are sum_l alpha_l (W_ih x_l): both are linear in the words, so one product per word
    per episode replaces a weight-matrix product per step (and per beam). Inference only.
    """
    if model.training:
        raise RuntimeError("folded instructions are for inference: call model.eval() first")
    with torch.no_grad():
        encoded = model.with_keys(encoded)
        folded_keys = encoded.keys @ model.text_query.weight
        gates = _folded_weights(model).text_input(encoded.context) if model.selfmon else None
    return encoded._replace(folded_keys=folded_keys, folded_text_gates=gates)


def candidate_table(model: SelfMonitoringAgent, projected: Tensor, precision: str = FLOAT32) -> CandidateTable:
    """Fold the decoder's candidate-side weights into g(v) for fast inference steps.

    The folded weights are detached, so tables are for inference (eval mode) only.
    """
    if model.training:
        raise RuntimeError("candidate tables are for inference: call model.eval() first")
    folded = _folded_weights(model, precision)
    products = folded.candidate_side(projected)  # (B, K+1, sum of widths)
    keys, vals, gates, action = (p.contiguous() for p in products.split(folded.candidate_widths, dim=-1))
    return CandidateTable(projected, keys, vals, gates, action)


def project(model: SelfMonitoringAgent, candidates: Tensor, mask: Tensor, precision: str = FLOAT32) -> Tensor:
    """``model.project`` (eval mode, masked) with g's weights stored in ``precision``."""
    if precision == FLOAT32:
        return model.project(candidates, mask)
    folded = _folded_weights(model, precision)
    out = candidates.new_zeros(*candidates.shape[:2], model.cfg.projected)
    out[mask] = torch.relu(folded.projection(candidates[mask]) + folded.projection_bias)
    return out


def step(
    model: SelfMonitoringAgent,
    encoded: Encoded,
    state: DecoderState,
    table: CandidateTable,
    action_mask: Tensor,
    precision: str = FLOAT32,
) -> StepOutput:
    """``model.step`` from a table: one decoder step over STOP + candidates, same masks and result.

    The two architectures order text attention and the LSTM update differently (as the
    model's ``_selfmon_step`` and ``_follower_step`` do); both end with the action logits.
    """
    encoded, action_mask, visual_mask = model.prepare_step(encoded, state, table.candidate_count, action_mask)
    folded = _folded_weights(model, precision)
    H = model.cfg.hidden
    progress = None
    if model.selfmon:  # text attention from h_{t-1}, then the LSTM over [x^, v^, a_{t-1}]
        state_products = folded.state_side(state.h)  # [W_hh h | W_h's h part]
        alpha, text = _folded_text_attention(model, encoded, state.h)
        if encoded.folded_text_gates is not None:
            text_gates = read_words(encoded, alpha, encoded.folded_text_gates)
        else:
            text_gates = folded.text_input(text)
        input_gates = state_products[:, : 4 * H] + text_gates
        beta, visual_values, h, c = _folded_recurrence(model, folded, state, table, visual_mask, input_gates)
        query = torch.cat([h, text], dim=1)
        if model.has_progress_monitor:
            gate = state_products[:, 4 * H :] + visual_values[:, 4 * H :] + model.progress_gate.bias
            progress = model._progress(encoded, alpha, gate, c)
    else:  # the LSTM over [v^, a_{t-1}], then text attention from h_t
        beta, _, h, c = _folded_recurrence(model, folded, state, table, visual_mask, folded.state_side(state.h))
        alpha, text = _folded_text_attention(model, encoded, h)
        query = torch.tanh(model.attention_out(torch.cat([text, h], dim=1)))
    logits = torch.bmm(table.action_keys, query.unsqueeze(2)).squeeze(2).masked_fill(~action_mask, -math.inf)
    return StepOutput(logits, progress, alpha, beta, DecoderState(h, c, state.prev_action, state.prev_action_gates))


# -- folded steps: same equations as the model's, candidate products from the table --------
def _folded_weights(model: SelfMonitoringAgent, precision: str = FLOAT32) -> FoldedWeights:
    """The decoder's weights regrouped by what they multiply; rebuilt when any weight changes.

    State side (H, *), every map applied to h_{t-1}: [W_hh | W_h's h part]. Candidate
    side (P, *), every map applied to a g(v): [W_v | W_ih's v^ part (| W_h's v^ part) |
    W_ih's a_{t-1} part | W_a]. Detached copies: for inference only. Kept on the model per
    precision (``model._folded``, dropped when ``to()`` replaces its tensors).
    """
    signature = model.weights_signature()
    if model._folded is None or model._folded[0] != signature:
        model._folded = (signature, {})
    built = model._folded[1]
    if precision in built:
        return built[precision]
    with torch.no_grad():
        H, P = model.cfg.hidden, model.cfg.projected
        w_ih = model.decoder_cell.weight_ih
        text_in = H if model.selfmon else 0  # width of the x^ part of the LSTM input
        w_visual_in, w_action_in = w_ih[:, text_in : text_in + P], w_ih[:, text_in + P :]
        state_side = [model.decoder_cell.weight_hh.t()]
        visual_values = [w_visual_in.t()]
        if model.has_progress_monitor:
            state_side.append(model.progress_gate.weight[:, :H].t())
            visual_values.append(model.progress_gate.weight[:, H:].t())
        blocks = [model.visual_query.weight, *visual_values, w_action_in.t(), model.action_query.weight]
        projection, projection_bias = _folded_projection(model) if precision != FLOAT32 else (None, None)
        built[precision] = FoldedWeights(
            state_side=WeightProduct(torch.cat(state_side, dim=1), precision),
            candidate_side=WeightProduct(torch.cat(blocks, dim=1), precision),
            candidate_widths=(H, sum(v.shape[1] for v in visual_values), 4 * H, model.action_query.weight.shape[1]),
            action_input=WeightProduct(w_action_in.t(), precision),
            text_input=WeightProduct(w_ih[:, :H].t(), precision) if model.selfmon else None,
            lstm_bias=model.decoder_cell.bias_ih + model.decoder_cell.bias_hh,
            projection=None if projection is None else WeightProduct(projection, precision),
            projection_bias=projection_bias,
            encoder=None if precision == FLOAT32 else _packed_lstm(model.encoder, precision),
        )
    return built[precision]


def _packed_lstm(lstm: nn.LSTM, precision: str) -> nn.Module:
    """A copy of ``lstm`` with fbgemm-packed weights (torch's dynamic quantization; same call signature)."""
    dtype = torch.qint8 if precision == "int8" else torch.float16
    with warnings.catch_warnings():  # torch.ao.quantization is marked deprecated in favour of torchao
        warnings.simplefilter("ignore")
        return torch.ao.quantization.quantize_dynamic(nn.Sequential(copy.deepcopy(lstm)), {nn.LSTM}, dtype=dtype)[0]


def _folded_projection(model: SelfMonitoringAgent) -> tuple[Tensor, Tensor]:
    """g's BN -> Linear -> BN in eval mode as one (F, P) weight and bias (the vision-blind zeros included).

    Each batch norm is x * a + b with a = gamma / sqrt(var + eps), b = beta - mean * a.
    """
    bn_in, fc, bn_out = model.project_features[:3]
    a_in = bn_in.weight / torch.sqrt(bn_in.running_var + bn_in.eps) * model.view_keep
    b_in = bn_in.bias - bn_in.running_mean * bn_in.weight / torch.sqrt(bn_in.running_var + bn_in.eps)
    a_out = bn_out.weight / torch.sqrt(bn_out.running_var + bn_out.eps)
    b_out = bn_out.bias - bn_out.running_mean * a_out
    weight = (fc.weight * a_in[None, :] * a_out[:, None]).t()
    return weight, (fc.weight @ b_in + fc.bias) * a_out + b_out


def _folded_recurrence(
    model: SelfMonitoringAgent,
    folded: FoldedWeights,
    state: DecoderState,
    table: CandidateTable,
    visual_mask: Tensor,
    input_gates: Tensor,
) -> tuple[Tensor, ...]:
    """Visual attention and the LSTM update from table products.

    ``input_gates`` = W_hh h_{t-1} plus the gates of any non-candidate LSTM input.
    Returns beta, the attended visual values (gates [+ progress-gate term]), h_t, c_t.
    """
    H = model.cfg.hidden
    beta = masked_softmax(torch.bmm(table.visual_keys, state.h.unsqueeze(2)).squeeze(2), visual_mask)
    visual_values = torch.bmm(beta.unsqueeze(1), table.visual_values).squeeze(1)
    prev_gates = state.prev_action_gates
    if prev_gates is None:  # state not produced by a table step (t = 0, or after a tensor step)
        prev_gates = folded.action_input(state.prev_action)
    gates = input_gates + visual_values[:, : 4 * H] + prev_gates + folded.lstm_bias
    i, f, g, o = gates.chunk(4, dim=1)
    c = torch.sigmoid(f) * state.c + torch.sigmoid(i) * torch.tanh(g)
    h = torch.sigmoid(o) * torch.tanh(c)
    return beta, visual_values, h, c


def _folded_text_attention(model: SelfMonitoringAgent, encoded: Encoded, h: Tensor) -> tuple[Tensor, Tensor]:
    if encoded.folded_keys is None:
        return model._text_attention(encoded, model.text_query(h))
    alpha = attend_words(encoded, encoded.folded_keys, h)
    return alpha, read_words(encoded, alpha, encoded.context)


# -- per-viewpoint cache of g(v) and tables ---------------------------------------------------
class _CacheEntry:
    __slots__ = ("projected", "table", "packed", "visits", "nbytes")

    def __init__(self, projected: Tensor) -> None:
        self.projected = projected  # (n, P) g(v) of the viewpoint's n actions
        self.table: CandidateTable | None = None  # (1, n, *) views into ``packed``
        self.packed: Tensor | None = None  # (n, sum of widths): the table's fields side by side
        self.visits = 0
        self.nbytes = projected.nelement() * projected.element_size()

    def pack(self, fields: Sequence[Tensor]) -> None:
        """Keep the table's (n, *) fields as one tensor, so a batch of tables stacks in one copy."""
        self.packed = torch.cat(list(fields), dim=1)
        self.table = CandidateTable(*self.packed.unsqueeze(0).split([f.shape[1] for f in fields], dim=-1))
        self.projected = self.table.projected[0]
        self.nbytes = self.packed.nelement() * self.packed.element_size()


class ProjectionCache:
    """Per-viewpoint g(v) and :class:`CandidateTable` for inference (eval mode only).

    g(v) is deterministic in eval mode (running batch-norm statistics, no dropout), so it
    depends only on a viewpoint's candidate features; a key that identifies them (e.g.
    ``(scan, viewpoint, heading)`` -- the orientation code is relative to the heading)
    lets every step, beam and episode that sees the viewpoint reuse it.

    A table costs about one decoder step's worth of weight reads to build and makes
    every later step at that viewpoint several times cheaper, so it only pays once the
    viewpoint is seen again: a key gets its table on its ``table_after``-th lookup (1 =
    at once; None = never in float32, for beam search, whose beams rarely stand at one viewpoint
    twice).
    Until every key of a batch has one, the batch gets plain g(v) tensors.
    The cache empties itself when the model's weights or statistics change, and keeps
    at most ``max_entries`` viewpoints and, if given, ``max_bytes`` of tensors, dropping
    the least recently used (at the paper preset an entry with its table is ~30 KB per
    action; a long-running node bounds its memory with ``max_bytes``).

    With a ``precision`` other than float32, g(v) and tables are computed from weights in
    that precision, and every viewpoint gets its table at once: the tensor step is the
    model's own float32 step, and a low-precision table costs a fraction of a step.
    """

    def __init__(
        self,
        model: SelfMonitoringAgent,
        table_after: int | None = 2,
        max_entries: int = 4096,
        max_bytes: int | None = None,
        precision: str = FLOAT32,
    ) -> None:
        if (table_after is not None and table_after < 1) or max_entries < 1:
            raise ValueError(f"table_after (or None) and max_entries must be >= 1, got {table_after} and {max_entries}")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1 or None, got {max_bytes}")
        check_precision(next(model.parameters()).device, precision)
        self.model = model
        self.precision = precision
        if precision != FLOAT32:
            table_after = 1  # a low-precision table costs a fraction of a (float32) tensor step
        self.table_after: float = math.inf if table_after is None else table_after
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.nbytes = 0  # tensors held, g(v) and tables
        self._entries: OrderedDict[Hashable, _CacheEntry] = OrderedDict()
        self._signature: tuple | None = None
        self.hits = 0  # lookups of a viewpoint whose g(v) was cached
        self.misses = 0  # lookups that had to compute g(v)
        self.tables_built = 0

    def __len__(self) -> int:
        return len(self._entries)

    def encode(self, tokens: Tensor, lengths: Tensor) -> Encoded:
        """``model.encode`` with the encoder LSTM's weights in the cache's precision."""
        if self.precision == FLOAT32:
            return self.model.encode(tokens, lengths)
        return self.model.encode(tokens, lengths, lstm=_folded_weights(self.model, self.precision).encoder)

    def clear(self) -> None:
        self._entries.clear()
        self.nbytes = 0

    def _evict(self, keep: int) -> None:
        """Drop the least recently used entries past the limits, never the ``keep`` most recent."""
        while len(self._entries) > keep and (
            len(self._entries) > self.max_entries or (self.max_bytes is not None and self.nbytes > self.max_bytes)
        ):
            _, entry = self._entries.popitem(last=False)
            self.nbytes -= entry.nbytes

    def lookup(
        self, keys: Sequence[Hashable], candidates: Tensor | Callable[[list[int]], Tensor], mask: Tensor
    ) -> Tensor | CandidateTable:
        """g(v) (B, K+1, P) or tables for a batch: ``keys`` (B,), ``candidates`` (B, K+1, F), ``mask`` (B, K+1).

        ``candidates`` may be a function of batch rows returning their (rows, K+1, F) features,
        so that a batch whose viewpoints are mostly cached (beams) collates only the others.
        """
        if self.model.training:
            raise RuntimeError("ProjectionCache needs the model in eval mode (g(v) is random in training)")
        if len(keys) != mask.shape[0] or (isinstance(candidates, Tensor) and mask.shape != candidates.shape[:2]):
            shape = tuple(candidates.shape) if isinstance(candidates, Tensor) else "(computed)"
            raise ValueError(f"got {len(keys)} keys for candidates {shape} and mask {tuple(mask.shape)}")
        signature = self.model.weights_signature()
        if signature != self._signature:
            self.clear()
            self._signature = signature
        first_row: dict[Hashable, int] = {}
        for b, key in enumerate(keys):
            if key not in self._entries:
                first_row.setdefault(key, b)
        missing = list(first_row.items())  # (key, a batch row holding its features)
        self.misses += len(missing)
        self.hits += len(keys) - len(missing)
        with torch.no_grad():
            if missing:
                rows = [b for _, b in missing]
                index = torch.tensor(rows, device=mask.device)
                features = candidates[index] if isinstance(candidates, Tensor) else candidates(rows)
                projected = project(self.model, features, mask[index], self.precision)
                for row, ((key, _), n) in enumerate(zip(missing, mask[index].sum(dim=1).tolist(), strict=False)):
                    self._entries[key] = _CacheEntry(projected[row, :n])
                    self.nbytes += self._entries[key].nbytes
            entries = [self._entries[key] for key in keys]
            for key in dict.fromkeys(keys):
                self._entries[key].visits += 1
                self._entries.move_to_end(key)
            used = len(dict.fromkeys(keys))
            self._evict(keep=used)
            if any(entry.visits < self.table_after for entry in entries):
                return _stack_rows([entry.projected for entry in entries], mask.shape[1])
            pending = list({id(e): e for e in entries if e.table is None}.values())
            if pending:
                width = max(e.projected.shape[0] for e in pending)
                tables = candidate_table(self.model, _stack_rows([e.projected for e in pending], width), self.precision)
                for row, entry in enumerate(pending):
                    self.nbytes -= entry.nbytes
                    entry.pack([t[row, : entry.projected.shape[0]] for t in tables])
                    self.nbytes += entry.nbytes
                self.tables_built += len(pending)
                self._evict(keep=used)
        if len(entries) == 1 and entries[0].projected.shape[0] == mask.shape[1]:
            return entries[0].table
        widths = [t.shape[-1] for t in entries[0].table]
        return CandidateTable(*_stack_rows([e.packed for e in entries], mask.shape[1]).split(widths, dim=-1))


def _stack_rows(rows: Sequence[Tensor], width: int) -> Tensor:
    """(n_i, D) tensors -> (len(rows), width, D), zero-padded (no copy for one full-width row)."""
    if len(rows) == 1 and rows[0].shape[0] == width:
        return rows[0].unsqueeze(0)
    # One concatenation and one gather: a per-row copy (pad_sequence) costs ~4x more for beams' hundreds of rows.
    lengths = np.fromiter((r.shape[0] for r in rows), dtype=np.int64, count=len(rows))
    flat = torch.cat([*rows, rows[0].new_zeros(1, rows[0].shape[1])])  # the last row pads
    starts = np.cumsum(lengths) - lengths
    columns = np.arange(width)
    index = np.where(columns < lengths[:, None], starts[:, None] + columns, len(flat) - 1)
    gathered = flat.index_select(0, torch.from_numpy(index.ravel()).to(flat.device))
    return gathered.view(len(rows), width, flat.shape[1])
