"""Greedy decoding with the world on the model's device: no host synchronisation per step.

:class:`~selfmon_ros.agent.decoding.Decoder` observes on the host, which the ROS stepper
needs (its views come in messages). On a GPU that costs a wait per step: log-probs and
choices come back, features and masks go out. Here the candidate tables of the batch's
scans (:mod:`graph_sim.candidate_tables`) and each candidate's view feature sit on the
device beside the model; a step builds features and masks by gathers, takes the argmax
and moves every walk, and nothing comes back until the batch is done. Walks that stopped
are stepped on, masked, unless ``until_all_stopped`` asks after every step whether one is
still walking (a host read: free on the CPU, a sync on a GPU).

The decisions are :class:`~selfmon_ros.agent.decoding.Decoder`'s greedy ones: the
argmax of the same step, STOP or a move, and after ``max_steps`` moves the end without
another step (``tests/test_device_greedy.py`` checks results and records against it, and
runs the loop on the meta device, where any read of a value fails).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from graph_sim.candidate_tables import Tables
from graph_sim.env import FeatureSource
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import N_VIEWS, ORIENTATION_REPEAT, STOP
from graph_sim.world import World
from selfmon_ros.agent.config import FLOAT32
from selfmon_ros.agent.decoding import GREEDY, Decision, Evaluation, View, choice
from selfmon_ros.agent.model import Encoded, SelfMonitoringAgent

_NO_FEATURES = np.zeros((0, 0), dtype=np.float32)  # a recorded View needs no features


def resolve_on_device(on_device: bool | None, device: torch.device, mode: str, precision: str) -> bool:
    """Whether greedy runs here: as asked, by default on a GPU; raises where it cannot."""
    if on_device is None:
        return device.type == "cuda" and mode == GREEDY and precision == FLOAT32
    if on_device and (mode != GREEDY or precision != FLOAT32):
        raise ValueError(f"on the device decodes greedy with float32 weights, not {mode} with {precision} weights")
    return on_device


class DeviceWorld:
    """Candidate tables and candidate view features of registered scans, as device tensors."""

    def __init__(
        self, world: World, features: FeatureSource, view_dim: int, device: torch.device, use_vision: bool = True
    ) -> None:
        self.world, self.features, self.view_dim, self.device = world, features, view_dim, device
        self.use_vision = use_vision
        self.tables = Tables.empty()
        self.offsets: dict[str, int] = {}  # scan name -> its first global node id
        self._visual: list[np.ndarray] = []
        self._uploaded: tuple[Tables, dict[str, Tensor]] | None = None

    def __len__(self) -> int:
        return len(self.tables.neighbours)  # candidate rows held

    def register(self, scans: Sequence[str]) -> None:
        """Tabulate scans not seen yet (their panoramas are read once, here); all or nothing."""
        new = [name for name in dict.fromkeys(scans) if name not in self.offsets]
        if not new:
            return
        graphs = [self.world[name] for name in new]
        offsets, first = {}, len(self.tables.node_names)
        for name, scan in zip(new, graphs, strict=True):
            offsets[name] = first
            first += len(scan)
        tables = self.tables.extended(graphs)
        visual = []
        for name, scan in zip(new, graphs, strict=True):
            for local, viewpoint in enumerate(scan.viewpoints):
                node = offsets[name] + local
                rows = slice(tables.indptr[node], tables.indptr[node + 1])
                if rows.start == rows.stop:
                    continue
                panorama = np.asarray(self.features(name, viewpoint), dtype=np.float32)
                if panorama.shape != (N_VIEWS, self.view_dim):
                    raise ValueError(
                        f"scan {name!r}, viewpoint {viewpoint!r}: view features have shape {panorama.shape}, "
                        f"expected ({N_VIEWS}, {self.view_dim})"
                    )
                visual.append(panorama[tables.views[rows]])
        self.tables = tables
        self.offsets.update(offsets)
        self._visual.extend(visual)

    def clear(self) -> None:
        self.__init__(self.world, self.features, self.view_dim, self.device, self.use_vision)

    def tensors(self) -> dict[str, Tensor]:
        """The tables as device tensors (uploaded again after a registration)."""
        if self._uploaded is None or self._uploaded[0] is not self.tables:
            self._uploaded = None  # the old tensors go before the new ones come
            t, device = self.tables, self.device
            # One row past the last candidate, never real: the padded columns of a step read it.
            visual = np.concatenate([*self._visual, np.zeros((1, self.view_dim), dtype=np.float32)])
            if not self.use_vision:
                visual = np.zeros_like(visual)
            counts = np.diff(t.indptr)

            def padded(values: np.ndarray) -> Tensor:
                return torch.as_tensor(np.append(values, np.zeros(1, dtype=values.dtype)), device=device)

            uploaded = {
                "indptr": torch.as_tensor(t.indptr, device=device),
                "neighbours": padded(t.neighbours),
                "headings": padded(t.headings),
                "elevations": padded(t.elevations),
                "visual": torch.as_tensor(visual, device=device),
                "columns": torch.arange(int(counts.max()) if len(counts) else 0, device=device),
            }
            self._uploaded = (t, uploaded)
        return self._uploaded[1]


@dataclass
class DeviceWalks:
    """A batch's greedy walks as the loop leaves them on the device: step t of walk b at [t, b]."""

    nodes: Tensor  # (T + 1, B) global node before step t (row T: where the walks ended)
    headings: Tensor  # (T + 1, B) float64 heading there
    chosen: Tensor  # (T, B) the argmax at step t
    walking: Tensor  # (T, B) bool: walk b decided at step t
    log_probs: Tensor  # (T, B, K + 1) float64
    progress: Tensor | None  # (T, B) float64
    text_attention: Tensor  # (T, B, L)

    def to_host(self) -> DeviceWalks:
        """Everything on the host: the batch's one read back (a copy per tensor)."""
        return DeviceWalks(*(None if t is None else t.cpu() for t in vars(self).values()))


def _wrap(angle: Tensor) -> Tensor:
    """graph_sim.world.wrap_angle on tensors: radians to (-pi, pi]."""
    wrapped = torch.pi - torch.remainder(torch.pi - angle, 2 * torch.pi)
    return torch.where(wrapped <= -torch.pi, wrapped + 2 * torch.pi, wrapped)


class CandidateInputs(NamedTuple):
    """One step of a batch of walks, gathered from the device tables."""

    features: Tensor  # (B, K+1, F): STOP (zeros), then each candidate's view feature + orientation code
    mask: Tensor  # (B, K+1) bool, STOP always True
    first: Tensor  # (B,) each walk's first candidate row
    rows: Tensor  # (B, K) candidate rows (the padding row past a walk's candidates)


def candidate_inputs(tables: dict[str, Tensor], nodes: Tensor, headings: Tensor) -> CandidateInputs:
    """What walks at global ``nodes`` facing ``headings`` (elevation 0, as after every move) observe.

    Padded to the widest node of the tables, not of the batch: the shapes never depend on values.
    """
    indptr, visual, columns = tables["indptr"], tables["visual"], tables["columns"]
    first = indptr[nodes]
    real = columns.unsqueeze(0) < (indptr[nodes + 1] - first).unsqueeze(1)  # (B, K)
    rows = (first.unsqueeze(1) + columns).clamp(max=len(tables["neighbours"]) - 1)
    rel_heading = _wrap(tables["headings"][rows] - headings.unsqueeze(1))
    rel_elevation = tables["elevations"][rows]
    code = torch.stack([rel_heading.sin(), rel_heading.cos(), rel_elevation.sin(), rel_elevation.cos()], dim=-1)
    code = code.repeat(1, 1, ORIENTATION_REPEAT)  # as graph_sim.panorama.orientation_features tiles it
    candidates = torch.cat([visual[rows], code.to(visual.dtype)], dim=-1) * real.unsqueeze(-1)
    stop_row = candidates.new_zeros(candidates.shape[0], 1, candidates.shape[-1])
    mask = torch.cat([real.new_ones(real.shape[0], 1), real], dim=1)
    return CandidateInputs(torch.cat([stop_row, candidates], dim=1), mask, first, rows)


def move(
    tables: dict[str, Tensor], step: CandidateInputs, moving: Tensor, chosen: Tensor, nodes: Tensor, headings: Tensor
) -> tuple[Tensor, Tensor]:
    """Nodes and headings after walks ``moving`` took candidate ``chosen`` - 1 of ``step``; the others stay."""
    taken = (step.first + chosen - 1).clamp(min=0, max=len(tables["neighbours"]) - 1)
    return (
        torch.where(moving, tables["neighbours"][taken], nodes),
        torch.where(moving, tables["headings"][taken], headings),
    )


def walk_greedy(
    model: SelfMonitoringAgent,
    encoded: Encoded,
    tables: dict[str, Tensor],
    nodes: Tensor,
    headings: Tensor,
    max_steps: int,
    until_all_stopped: bool = False,
) -> DeviceWalks:
    """Greedy walks from global ``nodes`` facing ``headings`` (B,), all on the tables' device.

    The model must be in eval mode (g(v)'s batch norms use their running statistics).
    """
    if model.training or max_steps < 1:
        raise ValueError(f"walk_greedy needs a model in eval mode and max_steps >= 1, got max_steps {max_steps}")
    encoded = model.with_keys(encoded)
    state = model.initial_state(encoded)
    walking = torch.ones_like(nodes, dtype=torch.bool)
    history: dict[str, list] = {field.name: [] for field in dataclasses.fields(DeviceWalks)}
    for _ in range(max_steps):
        step = candidate_inputs(tables, nodes, headings)
        projected = model.project_padded(step.features, step.mask)
        out = model.step(encoded, state, projected, step.mask)
        chosen = out.logits.argmax(dim=1)
        for name, value in (("nodes", nodes), ("headings", headings), ("chosen", chosen), ("walking", walking)):
            history[name].append(value)
        history["log_probs"].append(torch.log_softmax(out.logits.double(), dim=1))
        history["progress"].append(None if out.progress is None else out.progress.double())
        history["text_attention"].append(out.text_attention)
        state = model.advance(out, projected, chosen)
        walking = walking & (chosen != STOP)
        nodes, headings = move(tables, step, walking, chosen, nodes, headings)
        if until_all_stopped and not bool(walking.any()):
            break
    history["nodes"].append(nodes)
    history["headings"].append(headings)
    return DeviceWalks(**{name: None if values[0] is None else torch.stack(values) for name, values in history.items()})


def start_poses(world: DeviceWorld, chunk: Sequence[InstructionEpisode]) -> tuple[Tensor, Tensor]:
    """Global start nodes and headings of a chunk's episodes, on the world's device."""
    world.register([e.scan for e in chunk])
    nodes = [world.offsets[e.scan] + world.world[e.scan].index[e.path[0]] for e in chunk]
    headings = [float(e.heading) for e in chunk]
    device = world.device
    return (
        torch.tensor(nodes, dtype=torch.long, device=device),
        torch.tensor(headings, dtype=torch.float64, device=device),
    )


def decisions(walks: DeviceWalks, tables: Tables, lengths: Sequence[int]) -> list[list[tuple[Decision, tuple]]]:
    """Each walk's decisions with the pose it reached ((viewpoint, heading, elevation) or None on STOP).

    ``walks`` on the host; ``lengths`` are the instructions' token counts.
    """
    nodes, headings = walks.nodes.tolist(), walks.headings.tolist()
    chosen, walking = walks.chosen.tolist(), walks.walking.tolist()
    log_probs, attention = walks.log_probs.numpy(), walks.text_attention.numpy()
    progress = None if walks.progress is None else walks.progress.tolist()
    indptr = tables.indptr.tolist()
    out: list[list[tuple[Decision, tuple]]] = []
    for b, length in enumerate(lengths):
        walk = []
        for t in range(len(chosen)):
            if not walking[t][b]:
                break
            node, action = nodes[t][b], chosen[t][b]
            targets = tables.names[indptr[node] : indptr[node + 1]]
            view = View(None, tables.node_names[node], targets, _NO_FEATURES)
            evaluation = Evaluation(
                log_probs[t, b], None if progress is None else progress[t][b], attention[t, b, :length]
            )
            pose = None if action == STOP else (tables.node_names[nodes[t + 1][b]], headings[t + 1][b], 0.0)
            walk.append((choice(action, view, t, evaluation), pose))
        out.append(walk)
    return out
