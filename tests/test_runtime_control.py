"""Run-time control over real DDS: ~/cancel on both nodes, parameters set while the agent runs, /diagnostics."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, SetParameters
from std_msgs.msg import String
from std_srvs.srv import Trigger

import agent_processes
from agent_processes import TinyAgent, agent_command, node_process, received, ros_node, sim_command, spin_until
from selfmon_ros import episode_messages, messages
from selfmon_ros.agent.decoding import PROGRESS
from selfmon_ros.node_main import publisher

pytestmark = pytest.mark.ros


CALM_START_S = 8.0  # the sim's start delay in the cancel test
ANSWER_TRY_S = 5.0  # per try of an idempotent request; the tries together stop at the start timeout


class Services:
    """Service calls from one test node, one client per service, kept for the node's life.

    Fast DDS can report a service ready before the server has matched a client's reply reader,
    and then the first request of a fresh client goes unanswered (its reply is lost, the request
    itself served). So an idempotent request (parameters set or described, a cancel with nothing
    to cancel) is sent again every ``ANSWER_TRY_S`` until answered, and a request that changes
    something (a cancel of a running episode) is sent once, on a client that has been answered.
    """

    def __init__(self, node, executor) -> None:
        self.node, self.executor, self.clients, self.answered = node, executor, {}, set()

    def call(self, kind: type, service: str, request, idempotent: bool = False) -> object:
        if service not in self.clients:
            self.clients[service] = self.node.create_client(kind, service)
        client = self.clients[service]
        assert spin_until(self.executor, client.service_is_ready), f"no {service} service"
        assert idempotent or service in self.answered, f"{service}: call it idempotently first (its reply path)"
        deadline = time.monotonic() + agent_processes.START_TIMEOUT_S
        while True:
            future = client.call_async(request)
            try_s = min(ANSWER_TRY_S, deadline - time.monotonic()) if idempotent else agent_processes.START_TIMEOUT_S
            if spin_until(self.executor, future.done, timeout=max(try_s, 0.0)):
                self.answered.add(service)
                return future.result()
            client.remove_pending_request(future)
            assert idempotent and time.monotonic() < deadline, f"{service} did not answer"


def diagnostics_of(reports: list[DiagnosticArray], name: str) -> list[dict[str, str]]:
    return [{v.key: v.value for v in s.values} for r in reports for s in r.status if s.name == f"selfmon_ros: {name}"]


def test_sim_cancel_ends_the_episode_as_cancelled_and_diagnostics_count_it(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    # The start delay leaves time to call ~/cancel once with nothing to cancel (see Services).
    command = sim_command(
        tiny.root, "-p", "wait_for_agent:=false", "-p", "step_timeout:=60.0", "-p", f"start_delay:={CALM_START_S}"
    )
    with node_process("sim", command, node_env, tmp_path), ros_node("cancel_test") as (node, executor):
        results: list[dict] = received(node, String, messages.TOPIC_EPISODE_RESULT, lambda m: json.loads(m.data))
        reports: list[DiagnosticArray] = received(node, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
        announced: list[str] = received(node, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION, lambda m: m.key)
        services = Services(node, executor)
        nothing = services.call(Trigger, "/sim/cancel", Trigger.Request(), idempotent=True)
        assert not nothing.success and nothing.message == "no episode is running" and not announced
        assert spin_until(executor, lambda: bool(announced)), "no episode started"

        answer = services.call(Trigger, "/sim/cancel", Trigger.Request())
        assert answer.success and f"cancelled episode {announced[0]}" in answer.message
        assert spin_until(executor, lambda: bool(results))
        assert results[0]["instr_id"] == announced[0] and results[0]["status"] == episode_messages.STATUS_CANCELLED
        assert results[0]["metrics"]["success"] == 0.0  # scored as failed
        assert spin_until(
            executor, lambda: any(d.get("episodes_cancelled") == "1" for d in diagnostics_of(reports, "sim"))
        )
        values = diagnostics_of(reports, "sim")[-1]
        assert values["episodes_done"] == "1" and values["messages_rejected"] == "0"


def test_agent_mode_is_set_at_run_time_validated_and_applied_from_the_next_episode(
    tiny: TinyAgent, node_env, tmp_path: Path
) -> None:
    with node_process("agent", agent_command(tiny.checkpoint, PROGRESS), node_env, tmp_path) as agent:
        agent.wait_log("ready: checkpoint")  # its parameter services answer once it spins
        with ros_node("param_test") as (node, executor):
            services = Services(node, executor)
            reports: list[DiagnosticArray] = received(node, DiagnosticArray, messages.TOPIC_DIAGNOSTICS)
            announce = publisher(node, KeyValue, messages.TOPIC_EPISODE_INSTRUCTION)

            def set_parameter(name: str, value: ParameterValue) -> object:
                request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=value)])
                return services.call(SetParameters, "/agent/set_parameters", request, idempotent=True).results[0]

            string = ParameterType.PARAMETER_STRING
            integer = ParameterType.PARAMETER_INTEGER
            refused = set_parameter("mode", ParameterValue(type=string, string_value="beam"))
            assert not refused.successful and "mode must be one of" in refused.reason
            refused = set_parameter("max_backtracks", ParameterValue(type=integer, integer_value=-5))
            assert not refused.successful
            refused = set_parameter("checkpoint", ParameterValue(type=string, string_value="/elsewhere.pt"))
            assert not refused.successful  # read once, at start
            request = DescribeParameters.Request(names=["threads", "mode"])
            described = services.call(DescribeParameters, "/agent/describe_parameters", request, idempotent=True)
            described = described.descriptors
            assert described[0].read_only and described[0].integer_range[0].from_value == 0
            assert not described[1].read_only

            assert set_parameter("mode", ParameterValue(type=string, string_value="greedy")).successful
            assert spin_until(executor, lambda: bool(diagnostics_of(reports, "agent")))
            assert diagnostics_of(reports, "agent")[-1]["mode"] == PROGRESS  # until the next episode

            nothing = services.call(Trigger, "/agent/cancel", Trigger.Request(), idempotent=True)
            assert not nothing.success and nothing.message == "no episode is running"
            announce.publish(KeyValue(key="7_0", value=tiny.episodes[0].instruction))
            assert spin_until(executor, lambda: diagnostics_of(reports, "agent")[-1]["mode"] == "greedy")
            dropped = services.call(Trigger, "/agent/cancel", Trigger.Request())
            assert dropped.success and "dropped episode 7_0" in dropped.message
            assert spin_until(executor, lambda: diagnostics_of(reports, "agent")[-1]["episodes_cancelled"] == "1")
        assert "Traceback" not in agent.log()
