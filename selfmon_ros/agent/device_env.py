"""The training rollout with the world on the model's device: no host synchronisation per step.

:class:`graph_sim.env.BatchEnv` steps on the host, so a training step on a GPU reads the
sampled actions back before the next observation can be built. :class:`DeviceEnv` keeps
what a training batch needs beside the model instead: the candidate tables and views of
:class:`~selfmon_ros.agent.device_greedy.DeviceWorld`, and each episode's goal column of
its scan's shortest-path tables (next hop, distance to the goal). A step gathers the
features, the teacher action (the candidate that is the next hop, STOP at the goal) and
the progress target, and moves the walks, all with tensor operations.

Its observations are BatchEnv's, value for value up to float rounding in the
orientation code (``tests/test_device_env.py``); g(v) then runs over the fixed padded
width (:meth:`~selfmon_ros.agent.model.SelfMonitoringAgent.project_padded`), so a
training run here is the host one's maths, not its bits. Unless ``until_all_stopped``
asks after every step whether an episode still runs (free on the CPU, a read on a GPU),
a batch is stepped ``max_steps`` times; steps after the last episode ended count in no
loss and move no batch-norm statistic.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from graph_sim.env import SUCCESS_RADIUS, Goals
from graph_sim.formats import InstructionEpisode
from graph_sim.panorama import STOP
from selfmon_ros.agent.batching import StepInputs
from selfmon_ros.agent.device_greedy import DeviceWorld, candidate_inputs, move
from selfmon_ros.agent.model import SelfMonitoringAgent


class DeviceEnv:
    """A batch of training episodes stepped on ``world``'s device (the interface of ``train.HostRollout``)."""

    def __init__(
        self,
        world: DeviceWorld,
        max_steps: int,
        progress_radius: float = SUCCESS_RADIUS,
        until_all_stopped: bool | None = None,
    ) -> None:
        self.world, self.max_steps, self.progress_radius = world, max_steps, progress_radius
        self.until_all_stopped = world.device.type == "cpu" if until_all_stopped is None else until_all_stopped

    def reset(self, episodes: Sequence[InstructionEpisode]) -> None:
        """Start one walk per episode at its start, facing its heading; errors name the episode.

        Every viewpoint the start reaches must reach the goal (checked here, on the host),
        so no step can find the teacher without a way on; BatchEnv raises only when a walk
        gets to such a viewpoint. The panoramas of a new scan are all read here
        (:meth:`DeviceWorld.register`), not as walks reach them.
        """
        self.world.register([e.scan for e in episodes])
        goals = Goals.of(self.world.world, episodes, lambda name, scan: self.world.offsets[name])
        for ep in episodes:
            scan = self.world.world[ep.scan]
            start, goal = scan.index[ep.path[0]], scan.index[ep.path[-1]]
            if not np.isfinite(scan.distances[np.isfinite(scan.distances[start]), goal]).all():
                raise ValueError(
                    f"episode {ep.instr_id}: goal {ep.path[-1]} is unreachable from a viewpoint {ep.path[0]} reaches"
                )
        device = self.world.device
        self.tables = None  # a registration uploads the tables again: the old copy goes first
        self.tables = self.world.tensors()
        self.nodes, self.headings, self.start_distance, self.column_base, self.next_hop, self.goal_distance = (
            torch.as_tensor(values, device=device)
            for values in (
                goals.nodes,
                goals.headings,
                goals.start_distances,
                goals.column_base,
                goals.next_hop,
                goals.goal_distance,
            )
        )
        self.steps = torch.zeros_like(self.nodes)
        self.finished = torch.zeros_like(self.nodes, dtype=torch.bool)
        self._step = None

    def inputs(self) -> StepInputs:
        """This step's features, mask, teacher actions, progress targets and active rows (``real_rows`` None)."""
        step = self._step = candidate_inputs(self.tables, self.nodes, self.headings)
        column = self.column_base + self.nodes
        # Teacher: the candidate that is the next hop towards the goal (at the goal, none: STOP).
        hits = (self.tables["neighbours"][step.rows] == self.next_hop[column].unsqueeze(1)) & step.mask[:, 1:]
        teacher = (hits.long() * (self.tables["columns"] + 1)).sum(dim=1)  # one hit at most: its action
        distance = self.goal_distance[column]
        arrived = (distance < self.progress_radius) | (self.start_distance <= 0.0)
        progress = torch.where(arrived, 1.0, 1.0 - distance / torch.where(arrived, 1.0, self.start_distance))
        return StepInputs(step.features, step.mask, None, teacher, progress.float(), ~self.finished)

    def project(self, model: SelfMonitoringAgent, inputs: StepInputs) -> Tensor:
        """g(v) of the step; batch-norm statistics over every episode's rows while one is active (as on the host)."""
        return model.project_padded(inputs.features, inputs.mask, inputs.active.any().expand(len(inputs.active)))

    def step(self, chosen: Tensor) -> None:
        """Apply the actions (B,) on the device: STOP ends a walk, k >= 1 moves to candidate k - 1.

        The actions come from the step's mask (the policy's or the teacher's). One outside it
        cannot be refused without a read: it ends the walk where it stands, as STOP does.
        """
        live = ~self.finished
        valid = (chosen >= 0) & (chosen < self._step.mask.sum(dim=1))
        moving = live & valid & (chosen != STOP)
        self.nodes, self.headings = move(self.tables, self._step, moving, chosen, self.nodes, self.headings)
        self.steps = self.steps + moving.long()
        self.finished = self.finished | (live & ~moving) | (self.steps >= self.max_steps)

    @property
    def done(self) -> bool:
        """Whether every episode ended; False without asking unless ``until_all_stopped``."""
        return self.until_all_stopped and not bool((~self.finished).any())
