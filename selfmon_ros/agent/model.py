"""The self-monitoring navigation agent (Ma et al., ICLR 2019) and its follower baseline.

One decoder step of the ``selfmon`` arch (the paper's co-grounding decoder), with
x_l the encoded words, g(v_k) the projected candidates (k = 0 is STOP) and h, c the
decoder LSTM state; matrix shapes are written (in, out) like the paper's supplement:

* textual attention:  z_l = (W_x h_{t-1})^T PE(x_l), alpha = softmax over real words,
  x^_t = sum_l alpha_l x_l                                              W_x: H x H
* visual attention:   y_k = (W_v h_{t-1})^T g(v_k) over navigable candidates only
  (STOP and padding excluded), beta = softmax(y), v^_t = sum_k beta_k g(v_k)    W_v: H x P
* decoder LSTM:       h_t, c_t = LSTMCell([x^_t, v^_t, a_{t-1}]), a_{t-1} = g(v) of the
  previously chosen candidate (zeros at t = 0)
* action selection:   logit_k = (W_a [h_t, x^_t])^T g(v_k) over STOP + candidates,
  padded candidates get -inf                                              W_a: 2H x P
* progress monitor:   h_pm = sigmoid(W_h [h_{t-1}, v^_t]) * tanh(c_t),       W_h: (H+P) x H
  p_pm = tanh(W_pm [alpha_t zero-padded to max_words, h_pm])    W_pm: (max_words+H) x 1

g(v) = BN -> Linear(F -> P) -> BN -> Dropout -> ReLU, shared by visual attention and
action selection (and the previous-action input). Batch-norm statistics are taken over
real candidate rows only when :meth:`SelfMonitoringAgent.project` is given the mask (by
index) or in :meth:`~SelfMonitoringAgent.project_padded` (by weights, in fixed shapes for a
device loop), so padding never shifts them.

Instruction encoder: Embedding(V, E) -> Dropout -> LSTM(E -> H) over the packed
sequence. The decoder starts from h_0 = tanh(W_init h_enc) and c_0 = c_enc, where
h_enc, c_enc are the encoder's state after the last real word (as in the paper's and
Speaker-Follower's code: the linear+tanh lets the decoder re-map the encoder summary).
The sinusoidal positional encoding (Vaswani et al.) is added to the keys of textual
attention only; the attended values are the plain x_l.

The ``follower`` arch is Fried et al.'s panoramic follower: visual attention from
h_{t-1} (W_v), h_t, c_t = LSTMCell([v^_t, a_{t-1}]), then soft-dot attention over the
words from h_t without positional encoding (z_l = (W_x h_t)^T x_l), h~_t =
tanh(W_c [x^_t, h_t]) and logit_k = (W_a h~_t)^T g(v_k) (W_c: 2H x H, W_a: H x P). It
has no progress monitor.

Inference can run the same step from per-viewpoint tables of g(v)'s products with the
decoder's weights instead of a g(v) tensor: see :mod:`selfmon_ros.agent.folded`.

In training, g's first batch norm is folded into its Linear (see ``_project_rows``), so
the backward pass skips the gradient with respect to the Linear's input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from selfmon_ros.agent.config import AgentConfig
from selfmon_ros.agent.vocab import EOS_ID, PAD_ID

STOP_INDEX = 0  # column of STOP in every candidate tensor


class RowSlots(NamedTuple):
    """Where each decoder row sits in an (instructions, rows per instruction) grid."""

    rows: Tensor  # (R,) instruction of each row
    slots: Tensor  # (R,) its place among that instruction's rows
    width: int  # most rows of one instruction


def row_slots(rows: Tensor, instructions: int) -> RowSlots:
    """The slots of ``rows`` (R,) among ``instructions``; bookkept in numpy, as rows are few."""
    host = rows.cpu().numpy()
    counts = np.bincount(host, minlength=instructions)
    order = np.argsort(host, kind="stable")
    slots = np.empty_like(host)
    slots[order] = np.arange(len(host)) - (np.cumsum(counts) - counts)[host[order]]
    return RowSlots(rows, torch.from_numpy(slots).to(rows.device), int(counts.max()) if len(host) else 0)


def _gridded(values: Tensor, slots: RowSlots, instructions: int) -> Tensor:
    """(R, *) row values laid out as (instructions, width, *), zeros where an instruction has fewer rows."""
    grid = values.new_zeros(instructions, slots.width, *values.shape[1:])
    grid[slots.rows, slots.slots] = values
    return grid


class Encoded(NamedTuple):
    """The encoded instructions of a batch (``keys`` = what textual attention scores)."""

    context: Tensor  # (B, L, H) encoder outputs x_l; zeros after each instruction's end
    mask: Tensor  # (B, L) bool, True = real word
    h: Tensor  # (B, H) initial decoder hidden state
    c: Tensor  # (B, H) initial decoder cell state
    keys: Tensor | None = None  # (B, L, H) PE(x_l) for selfmon, x_l for follower
    folded_keys: Tensor | None = None  # (B, L, H) keys @ W_x: score_l = h . folded_key_l (inference)
    folded_text_gates: Tensor | None = None  # (B, L, 4H) LSTM input gates of each x_l (selfmon inference)
    rows: RowSlots | None = None  # the instruction each decoder row attends over; None: row i -> i

    def select(self, index: Tensor) -> Encoded:
        """Decoder rows ``index`` (beams of one instruction, the unfinished rows of a batch).

        Only h and c are copied: the (B, L, *) word tensors stay as they are and ``rows`` says
        which instruction each row reads, so beams never copy their instruction's words.
        """
        instructions = self.context.shape[0]
        if (
            self.rows is None
            and index.numel() == instructions
            and torch.equal(index, torch.arange(instructions, device=index.device))
        ):
            return self
        rows = row_slots(index if self.rows is None else self.rows.rows.index_select(0, index), instructions)
        return self._replace(h=self.h.index_select(0, index), c=self.c.index_select(0, index), rows=rows)

    def instruction(self, row: int) -> Encoded:
        """Instruction ``row`` alone, as wide as it is encoded alone (a batch encoded for several steppers)."""
        if self.rows is not None:
            raise ValueError("instruction() needs the encoder's own rows (rows is None)")
        width = int(self.mask[row].sum())
        rows = slice(row, row + 1)
        return Encoded(
            *(
                None if t is None else t[rows] if name in ("h", "c") else t[rows, :width].contiguous()
                for name, t in zip(self._fields, self, strict=True)
            )
        )

    def materialized(self) -> Encoded:
        """The same rows with their words copied out (``rows`` None), e.g. to join with other batches."""
        if self.rows is None:
            return self
        words = {name: getattr(self, name) for name in ("context", "mask", "keys", "folded_keys", "folded_text_gates")}
        copied = {name: None if t is None else t.index_select(0, self.rows.rows) for name, t in words.items()}
        return self._replace(**copied, rows=None)


class DecoderState(NamedTuple):
    """Decoder recurrent state plus the previous action's projected feature."""

    h: Tensor  # (B, H)
    c: Tensor  # (B, H)
    prev_action: Tensor  # (B, P) g(v) of the previously chosen candidate (zeros at t = 0)
    prev_action_gates: Tensor | None = None  # (B, 4H) its LSTM input gates, when a table gave them

    def select(self, index: Tensor) -> DecoderState:
        """Rows ``index`` of the batch (beam search reordering)."""
        return DecoderState(*(None if t is None else t.index_select(0, index) for t in self))


class StepOutput(NamedTuple):
    logits: Tensor  # (B, K+1), -inf where the action mask is False
    progress: Tensor | None  # (B,) p_pm in [-1, 1]; None without a progress monitor
    text_attention: Tensor  # (B, L) alpha_t
    visual_attention: Tensor  # (B, K+1) beta_t; 0 for STOP and padding
    state: DecoderState  # h_t, c_t; prev_action still a_{t-1} until advance()


class CandidateTable(NamedTuple):
    """g(v) of a batch of viewpoints with its products with the decoder's weights.

    Built and stepped by :mod:`selfmon_ros.agent.folded` (inference only); here because
    :meth:`SelfMonitoringAgent.advance` takes one as it takes a g(v) tensor.
    """

    projected: Tensor  # (B, K+1, P) g(v)
    visual_keys: Tensor  # (B, K+1, H) W_v^T g(v_k): visual-attention score = h_{t-1} . key
    visual_values: Tensor  # (B, K+1, 4H [+ H]) LSTM gates of g(v_k) [, progress-gate term]
    action_gates: Tensor  # (B, K+1, 4H) LSTM gates of g(v_k) as the previous action
    action_keys: Tensor  # (B, K+1, 2H | H) W_a^T g(v_k): logit = query . key

    @property
    def candidate_count(self) -> int:
        return self.projected.shape[1]


class LossTerms(NamedTuple):
    """Sums over the active rows of one step; divide by ``count`` after summing steps."""

    cross_entropy: Tensor  # scalar
    progress_mse: Tensor  # scalar (0 without a progress monitor)
    count: Tensor  # scalar, number of active rows


def positional_encoding(length: int, dim: int) -> Tensor:
    """Sinusoidal position codes (Vaswani et al. 2017): (length, dim)."""
    position = torch.arange(length, dtype=torch.float32).unsqueeze(1)
    rate = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * rate)
    table[:, 1::2] = torch.cos(position * rate)[:, : dim // 2]
    return table


def attend_words(encoded: Encoded, keys: Tensor, query: Tensor) -> Tensor:
    """Textual attention weights (R, L) of each row's ``query`` (R, H) over its instruction's ``keys`` (B, L, H)."""
    slots = encoded.rows
    if slots is None:  # query x keys^T, not keys x query: its backward to the query is a plain (not transposed) read
        return masked_softmax(torch.bmm(query.unsqueeze(1), keys.transpose(1, 2)).squeeze(1), encoded.mask)
    scores = torch.bmm(_gridded(query, slots, keys.shape[0]), keys.transpose(1, 2))[slots.rows, slots.slots]
    return masked_softmax(scores, encoded.mask[slots.rows])


def read_words(encoded: Encoded, alpha: Tensor, values: Tensor) -> Tensor:
    """sum_l alpha_l values_l (R, *) of each row over its instruction's per-word ``values`` (B, L, *)."""
    slots = encoded.rows
    if slots is None:
        return torch.bmm(alpha.unsqueeze(1), values).squeeze(1)
    return torch.bmm(_gridded(alpha, slots, values.shape[0]), values)[slots.rows, slots.slots]


def row_mask(encoded: Encoded) -> Tensor:
    """(R, L) the words of each decoder row's instruction."""
    return encoded.mask if encoded.rows is None else encoded.mask[encoded.rows.rows]


def relative_attention(alpha: Tensor, mask: Tensor, bins: int) -> Tensor:
    """Attention (R, L) summed into ``bins`` bins of relative position: word l of L goes to bin floor(l * bins / L).

    Padding positions land in the last bin, but masked_softmax made their weight exactly 0.
    """
    lengths = mask.sum(dim=1, keepdim=True).clamp(min=1)
    position = torch.arange(alpha.shape[1], device=alpha.device).unsqueeze(0)
    index = torch.div(position * bins, lengths, rounding_mode="floor").clamp(max=bins - 1)
    return alpha.new_zeros(alpha.shape[0], bins).scatter_add(1, index, alpha)


def masked_softmax(scores: Tensor, mask: Tensor) -> Tensor:
    """Softmax over ``mask``-True entries; exactly 0 elsewhere, all-zero rows if none is True.

    Masked scores are replaced (not added to), so huge or non-finite scores in masked
    slots cannot leak into the result.
    """
    filled = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    return torch.softmax(filled, dim=-1) * mask


class SelfMonitoringAgent(nn.Module):
    """Instruction encoder + co-grounding decoder (+ progress monitor), or the follower."""

    def __init__(self, cfg: AgentConfig, vocab_size: int) -> None:
        super().__init__()
        if vocab_size <= EOS_ID:
            raise ValueError(f"vocab_size must include the specials (> {EOS_ID}), got {vocab_size}")
        self.cfg = cfg
        self.vocab_size = vocab_size
        E, H, P, F_, L = cfg.word_embedding, cfg.hidden, cfg.projected, cfg.feature_dim, cfg.max_words
        self.selfmon = cfg.arch == "selfmon"
        self.has_progress_monitor = self.selfmon and cfg.progress_monitor

        # instruction encoder
        self.embedding = nn.Embedding(vocab_size, E, padding_idx=PAD_ID)
        self.encoder_dropout = nn.Dropout(cfg.encoder_dropout)
        self.encoder = nn.LSTM(E, H, batch_first=True)
        self.init_state = nn.Linear(H, H)  # W_init: h_0 = tanh(W_init h_enc)
        self.register_buffer("position_codes", positional_encoding(L, H), persistent=False)

        # g(v), shared by visual attention, action selection and the previous-action input
        self.project_features = nn.Sequential(
            nn.BatchNorm1d(F_), nn.Linear(F_, P), nn.BatchNorm1d(P), nn.Dropout(cfg.feature_dropout), nn.ReLU()
        )
        view_keep = torch.ones(F_)
        if not cfg.use_vision:
            view_keep[: cfg.view_dim] = 0.0  # vision-blind: only the orientation code remains
        self.register_buffer("view_keep", view_keep, persistent=False)

        # decoder (bilinear attention maps carry no bias: they only ever form dot products)
        self.text_query = nn.Linear(H, H, bias=False)  # W_x
        self.visual_query = nn.Linear(H, P, bias=False)  # W_v
        if self.selfmon:
            self.decoder_cell = nn.LSTMCell(H + 2 * P, H)  # input [x^_t, v^_t, a_{t-1}]
            self.action_query = nn.Linear(2 * H, P, bias=False)  # W_a on [h_t, x^_t]
            self.progress_gate = nn.Linear(H + P, H) if self.has_progress_monitor else None  # W_h
            self.progress_head = nn.Linear(L + H, 1) if self.has_progress_monitor else None  # W_pm
            self.attention_out = None
        else:
            self.decoder_cell = nn.LSTMCell(2 * P, H)  # input [v^_t, a_{t-1}]
            self.attention_out = nn.Linear(2 * H, H, bias=False)  # W_c: h~ = tanh(W_c [x^_t, h_t])
            self.action_query = nn.Linear(H, P, bias=False)  # W_a on h~_t
            self.progress_gate = None
            self.progress_head = None
        self._folded: tuple | None = None  # (weights_signature, {precision: FoldedWeights}), see folded._folded_weights
        self._state_tensors: list[Tensor] | None = None  # parameters + buffers, see weights_signature

    # -- instruction encoder -----------------------------------------------------------
    def encode(self, tokens: Tensor, lengths: Tensor, lstm: nn.Module | None = None) -> Encoded:
        """Encode padded token ids (B, L) with true ``lengths`` (B,) (each >= 1).

        ``lstm`` replaces the encoder LSTM at inference (a reduced-precision copy: ``ProjectionCache.encode``).
        """
        if tokens.dim() != 2 or lengths.shape != tokens.shape[:1]:
            raise ValueError(
                f"tokens must be (B, L) and lengths (B,), got {tuple(tokens.shape)} and {tuple(lengths.shape)}"
            )
        if not self.cfg.use_language:  # language-blind: every instruction is a lone <eos>
            tokens = torch.full((tokens.shape[0], 1), EOS_ID, dtype=torch.long, device=tokens.device)
            lengths = torch.ones(tokens.shape[0], dtype=torch.long)
        lengths_cpu = lengths.detach().to("cpu", torch.long)
        if tokens.shape[1] > self.cfg.max_words:
            raise ValueError(f"instructions are {tokens.shape[1]} tokens long; max_words is {self.cfg.max_words}")
        if bool((lengths_cpu < 1).any()) or int(lengths_cpu.max()) > tokens.shape[1]:
            raise ValueError(f"lengths must be in 1..{tokens.shape[1]}, got {lengths_cpu.tolist()}")
        embedded = self.encoder_dropout(self.embedding(tokens))
        mask = torch.arange(tokens.shape[1], device=tokens.device)[None, :] < lengths_cpu.to(tokens.device)[:, None]
        if lstm is None and torch.is_grad_enabled() and embedded.requires_grad and tokens.device.type == "cpu":
            context, h_enc, c_enc = self._encode_loop(embedded, lengths_cpu)
        else:
            packed = pack_padded_sequence(embedded, lengths_cpu, batch_first=True, enforce_sorted=False)
            outputs, (h_n, c_n) = (self.encoder if lstm is None else lstm)(packed)
            context, _ = pad_packed_sequence(outputs, batch_first=True, total_length=tokens.shape[1])
            h_enc, c_enc = h_n[-1], c_n[-1]
        h0 = torch.tanh(self.init_state(h_enc))
        # pad_packed_sequence's batch-first result is a transposed view: every step's read of it would copy it
        return self.with_keys(Encoded(context.contiguous(), mask, h0, c_enc))

    def _encode_loop(self, embedded: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The encoder LSTM as a plain loop over time: same result as the packed ``nn.LSTM`` call.

        For CPU training only: torch's CPU backward through a packed sequence re-zeroes and
        re-adds the whole packed gate buffer at every time step, which costs more than the
        LSTM's own arithmetic. Here the instructions are taken longest first (the packed
        layout), the input gates of every real word are one product, and step t runs only the
        instructions still longer than t, so forward and backward are proportional to the
        words, not to batch x longest instruction.
        """
        lstm = self.encoder
        packed = pack_padded_sequence(embedded, lengths, batch_first=True, enforce_sorted=False)
        input_gates = F.linear(packed.data, lstm.weight_ih_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0)
        batch, H = embedded.shape[0], self.cfg.hidden
        h = embedded.new_zeros(batch, H)  # the running instructions' states, in packed (longest first) order
        c = embedded.new_zeros(batch, H)
        ended: list[tuple[Tensor, Tensor]] = []  # final states of the instructions that ended, shortest first
        recurrent = lstm.weight_hh_l0.t()
        outputs = []
        running_per_step = packed.batch_sizes.tolist()  # instructions still running at each time step
        for gates_in, running in zip(input_gates.split(running_per_step), running_per_step, strict=True):
            if running < h.shape[0]:  # the shortest instructions have ended: their states stay as they are
                ended.append((h[running:], c[running:]))
                h, c = h[:running], c[:running]
            i, f, g, o = torch.addmm(gates_in, h, recurrent).chunk(4, dim=1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            outputs.append(h)
        h = torch.cat([h, *(state for state, _ in reversed(ended))])
        c = torch.cat([c, *(state for _, state in reversed(ended))])
        context, _ = pad_packed_sequence(
            packed._replace(data=torch.cat(outputs)), batch_first=True, total_length=embedded.shape[1]
        )
        return context, h[packed.unsorted_indices], c[packed.unsorted_indices]

    def with_keys(self, encoded: Encoded) -> Encoded:
        """``encoded`` with its textual-attention keys filled in: x_l + PE(l) for selfmon, x_l for follower."""
        if encoded.keys is not None:
            return encoded
        context = encoded.context
        return encoded._replace(keys=context + self.position_codes[: context.shape[1]] if self.selfmon else context)

    def initial_state(self, encoded: Encoded) -> DecoderState:
        batch = encoded.h.shape[0]
        return DecoderState(encoded.h, encoded.c, encoded.h.new_zeros(batch, self.cfg.projected))

    # -- candidates --------------------------------------------------------------------
    def project(self, candidates: Tensor, mask: Tensor | None = None, real_rows: Tensor | None = None) -> Tensor:
        """g(v) of (B, K+1, F) candidate features -> (B, K+1, P).

        With ``mask`` (B, K+1) only real rows go through g (so batch-norm statistics ignore
        padding) and padded rows come out exactly 0. ``real_rows``, the flat indices of
        ``mask``'s True entries (computed on the host), picks the same rows without the
        device having to count them (boolean indexing waits for a GPU).
        """
        candidates = self._checked_candidates(candidates)
        if mask is None:
            flat = self._project_rows(candidates.reshape(-1, candidates.shape[-1]))
            return flat.view(*candidates.shape[:2], -1)
        if real_rows is None:  # the rows boolean indexing by the mask picks, in its order
            real_rows = mask.flatten().nonzero().squeeze(1)
        out = candidates.new_zeros(*candidates.shape[:2], self.cfg.projected)
        out.view(-1, self.cfg.projected)[real_rows] = self._project_rows(
            candidates.reshape(-1, candidates.shape[-1])[real_rows]
        )
        return out

    def project_padded(self, candidates: Tensor, mask: Tensor, counted: Tensor | None = None) -> Tensor:
        """:meth:`project` with ``mask`` in fixed shapes, so a device never counts rows: every row goes
        through g and padded rows come out 0.

        In training the batch norms take their statistics over ``mask``'s rows by weights
        (``counted`` (B,) False leaves a batch row out; with fewer than two rows counted the
        running statistics stay as they are). The same maths as :meth:`project`, not the same bits.
        """
        candidates = self._checked_candidates(candidates)
        flat = candidates.reshape(-1, candidates.shape[-1])
        keep = mask.reshape(-1, 1).to(flat.dtype)
        if not self.training:
            return (self.project_features(flat) * keep).view(*candidates.shape[:2], -1)
        weights = keep if counted is None else (mask & counted.unsqueeze(1)).reshape(-1, 1).to(flat.dtype)
        bn_in, _, bn_out, dropout, relu = self.project_features
        with torch.no_grad():  # bn_in's affine part is folded into the Linear, as in _project_rows
            normalised = _masked_batch_norm(flat, weights, bn_in, affine=False)
        out = relu(dropout(_masked_batch_norm(self._folded_linear(normalised), weights, bn_out)))
        return (out * keep).view(*candidates.shape[:2], -1)

    def _checked_candidates(self, candidates: Tensor) -> Tensor:
        """(B, K+1, F) candidate features, the view part zeroed for a vision-blind agent."""
        if candidates.dim() != 3 or candidates.shape[-1] != self.cfg.feature_dim:
            raise ValueError(f"candidates must be (B, K+1, {self.cfg.feature_dim}), got {tuple(candidates.shape)}")
        return candidates if self.cfg.use_vision else candidates * self.view_keep

    def _project_rows(self, rows: Tensor) -> Tensor:
        """g of (N, F) rows. In training the first batch norm is folded into the Linear.

        The first BN normalises data, which needs no gradient, so FC(gamma * n + beta) is
        computed as (W diag gamma) n + (W beta + b): autograd then forms only the weight
        gradient (N x P x F) and never the FC input gradient (another N x P x F product)
        that the plain module chain computes just to reach gamma and beta.
        """
        bn_in, _, bn_out, dropout, relu = self.project_features
        if not (self.training and bn_in.training and bn_in.affine and bn_in.track_running_stats) or rows.requires_grad:
            return self.project_features(rows)
        if rows.shape[0] < 2:
            raise ValueError("batch norm in training needs more than one candidate row per batch")
        with torch.no_grad():  # what bn_in does, minus its affine part: batch statistics + running update
            bn_in.num_batches_tracked.add_(1)
            momentum = 1.0 / float(bn_in.num_batches_tracked) if bn_in.momentum is None else bn_in.momentum
            normalised = F.batch_norm(
                rows, bn_in.running_mean, bn_in.running_var, None, None, True, momentum, bn_in.eps
            )
        return relu(dropout(bn_out(self._folded_linear(normalised))))

    def _folded_linear(self, normalised: Tensor) -> Tensor:
        """g's Linear after its first batch norm's affine part, as one product: (W diag gamma) n + (W beta + b)."""
        bn_in, fc = self.project_features[0], self.project_features[1]
        return F.linear(normalised, fc.weight * bn_in.weight, torch.addmv(fc.bias, fc.weight, bn_in.bias))

    def weights_signature(self) -> tuple:
        """Changes whenever a parameter or batch-norm statistic changes (in place or by ``to()``)."""
        if self._state_tensors is None:
            self._state_tensors = [*self.parameters(), *self.buffers()]
        first = self._state_tensors[0]
        return (first.device, first.dtype, *(t._version for t in self._state_tensors))

    def _apply(self, fn, recurse=True):  # .to() / .cuda() / .double() may replace tensors
        self._state_tensors = None
        self._folded = None
        return super()._apply(fn, recurse)

    # -- decoder -----------------------------------------------------------------------
    def prepare_step(
        self, encoded: Encoded, state: DecoderState, count: int, action_mask: Tensor
    ) -> tuple[Encoded, Tensor, Tensor]:
        """What every decoder step starts from: ``encoded`` with its keys, the action and visual masks.

        ``action_mask`` (B, ``count``) True = real action; STOP (column 0) is always
        selectable whatever the mask says, and visual attention sees neither STOP nor padding.
        """
        if action_mask.shape != (state.h.shape[0], count):
            raise ValueError(f"action_mask must be {(state.h.shape[0], count)}, got {tuple(action_mask.shape)}")
        stop_column = torch.zeros_like(action_mask)
        stop_column[:, STOP_INDEX] = True
        action_mask = action_mask | stop_column
        visual_mask = action_mask & ~stop_column
        return self.with_keys(encoded), action_mask, visual_mask

    def step(self, encoded: Encoded, state: DecoderState, projected: Tensor, action_mask: Tensor) -> StepOutput:
        """One decoder step over STOP + candidates from g(v) ``projected`` (B, K+1, P).

        ``action_mask`` (B, K+1) True = real action; STOP (column 0) is always selectable
        whatever the mask says. A :class:`CandidateTable` steps through ``folded.step``.
        """
        if isinstance(projected, CandidateTable):
            raise TypeError("model.step takes a g(v) tensor; step a CandidateTable with folded.step")
        encoded, action_mask, visual_mask = self.prepare_step(encoded, state, projected.shape[1], action_mask)
        if self.selfmon:
            return self._selfmon_step(encoded, state, projected, action_mask, visual_mask)
        return self._follower_step(encoded, state, projected, action_mask, visual_mask)

    def advance(self, step: StepOutput, projected: Tensor | CandidateTable, chosen: Tensor) -> DecoderState:
        """The state for the next step after taking action ``chosen`` (B,)."""
        rows = torch.arange(chosen.shape[0], device=chosen.device)
        if isinstance(projected, CandidateTable):
            return step.state._replace(
                prev_action=projected.projected[rows, chosen], prev_action_gates=projected.action_gates[rows, chosen]
            )
        return step.state._replace(prev_action=projected[rows, chosen], prev_action_gates=None)

    def _text_attention(self, encoded: Encoded, query: Tensor) -> tuple[Tensor, Tensor]:
        alpha = attend_words(encoded, encoded.keys, query)
        return alpha, read_words(encoded, alpha, encoded.context)

    def _progress(self, encoded: Encoded, alpha: Tensor, gate_preactivation: Tensor, c: Tensor) -> Tensor:
        h_pm = torch.sigmoid(gate_preactivation) * torch.tanh(c)
        if self.cfg.monitor_attention == "relative":
            read = relative_attention(alpha, row_mask(encoded), self.cfg.max_words)
        else:
            read = F.pad(alpha, (0, self.cfg.max_words - alpha.shape[1]))
        return torch.tanh(self.progress_head(torch.cat([read, h_pm], dim=1))).squeeze(1)

    def _selfmon_step(
        self, encoded: Encoded, state: DecoderState, projected: Tensor, action_mask: Tensor, visual_mask: Tensor
    ) -> StepOutput:
        alpha, text = self._text_attention(encoded, self.text_query(state.h))
        visual_scores = torch.bmm(projected, self.visual_query(state.h).unsqueeze(2)).squeeze(2)
        beta = masked_softmax(visual_scores, visual_mask)
        visual = torch.bmm(beta.unsqueeze(1), projected).squeeze(1)
        h, c = self.decoder_cell(torch.cat([text, visual, state.prev_action], dim=1), (state.h, state.c))
        action_query = self.action_query(torch.cat([h, text], dim=1))
        logits = torch.bmm(projected, action_query.unsqueeze(2)).squeeze(2).masked_fill(~action_mask, -math.inf)
        progress = None
        if self.has_progress_monitor:
            previous_h, monitor_visual, monitor_alpha, monitor_c = state.h, visual, alpha, c
            if self.cfg.monitor_gradient == "monitor":  # the MSE stops at the monitor's inputs
                previous_h, monitor_visual, monitor_alpha, monitor_c = (t.detach() for t in (state.h, visual, alpha, c))
            gate = self.progress_gate(torch.cat([previous_h, monitor_visual], dim=1))
            progress = self._progress(encoded, monitor_alpha, gate, monitor_c)
        return StepOutput(logits, progress, alpha, beta, DecoderState(h, c, state.prev_action, state.prev_action_gates))

    def _follower_step(
        self, encoded: Encoded, state: DecoderState, projected: Tensor, action_mask: Tensor, visual_mask: Tensor
    ) -> StepOutput:
        visual_scores = torch.bmm(projected, self.visual_query(state.h).unsqueeze(2)).squeeze(2)
        beta = masked_softmax(visual_scores, visual_mask)
        visual = torch.bmm(beta.unsqueeze(1), projected).squeeze(1)
        h, c = self.decoder_cell(torch.cat([visual, state.prev_action], dim=1), (state.h, state.c))
        alpha, text = self._text_attention(encoded, self.text_query(h))
        h_tilde = torch.tanh(self.attention_out(torch.cat([text, h], dim=1)))
        logits = torch.bmm(projected, self.action_query(h_tilde).unsqueeze(2)).squeeze(2)
        logits = logits.masked_fill(~action_mask, -math.inf)
        return StepOutput(logits, None, alpha, beta, DecoderState(h, c, state.prev_action, state.prev_action_gates))


def _masked_batch_norm(x: Tensor, weights: Tensor, bn: nn.BatchNorm1d, affine: bool = True) -> Tensor:
    """``bn`` in training over the rows of ``x`` (N, C) whose ``weights`` (N, 1) are 1, the others 0.

    Biased variance to normalise, unbiased into the running statistics with ``bn``'s
    momentum, as ``F.batch_norm`` does. Where fewer than two rows count (torch would raise;
    a device cannot without a read), the running statistics are left alone.
    """
    if bn.momentum is None:
        raise ValueError("masked batch norm needs a batch norm with a momentum (not a cumulative average)")
    count = weights.sum()
    rows = count.clamp(min=1.0)
    mean = (x * weights).sum(dim=0) / rows
    centred = x - mean
    seen = count > 1
    # Fewer than two rows (steps after every episode ended): unit variance, not 1 / sqrt(eps) gains.
    variance = torch.where(seen, (centred.square() * weights).sum(dim=0) / rows, 1.0)
    with torch.no_grad():
        momentum = bn.momentum
        unbiased = variance * rows / (rows - 1).clamp(min=1.0)
        bn.running_mean.copy_(torch.where(seen, torch.lerp(bn.running_mean, mean, momentum), bn.running_mean))
        bn.running_var.copy_(torch.where(seen, torch.lerp(bn.running_var, unbiased, momentum), bn.running_var))
        bn.num_batches_tracked.add_(seen.to(bn.num_batches_tracked.dtype))
    normalised = centred * torch.rsqrt(variance + bn.eps)
    return normalised * bn.weight + bn.bias if affine else normalised


def loss_terms(
    output: StepOutput, target_action: Tensor, target_progress: Tensor, active: Tensor, check_targets: bool = True
) -> LossTerms:
    """Per-step loss sums over ``active`` (B,) rows; raises if a target action is masked (``check_targets``:
    a read of the logits, which training does on the host instead)."""
    active = active.bool()
    target_logits = output.logits.gather(1, target_action.unsqueeze(1)).squeeze(1)
    if check_targets and bool((torch.isneginf(target_logits) & active).any()):
        bad = torch.nonzero(torch.isneginf(target_logits) & active).flatten().tolist()
        raise ValueError(f"target action is a padded (masked) candidate in rows {bad}")
    weights = active.to(output.logits.dtype)
    safe_logits = output.logits.masked_fill(~active.unsqueeze(1), 0.0)  # inactive rows may be all -inf
    ce = (F.cross_entropy(safe_logits, target_action.masked_fill(~active, 0), reduction="none") * weights).sum()
    if output.progress is None:
        mse = ce.new_zeros(())
    else:
        mse = (((output.progress - target_progress.to(output.progress.dtype)) ** 2) * weights).sum()
    return LossTerms(ce, mse, weights.sum())


def combine_losses(terms: Sequence[LossTerms], loss_lambda: float) -> Tensor:
    """The paper's loss, lambda * mean CE + (1 - lambda) * mean MSE, over all active steps."""
    count = torch.stack([t.count for t in terms]).sum().clamp_min(1.0)
    ce = torch.stack([t.cross_entropy for t in terms]).sum() / count
    mse = torch.stack([t.progress_mse for t in terms]).sum() / count
    return loss_lambda * ce + (1.0 - loss_lambda) * mse
