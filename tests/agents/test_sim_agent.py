"""The adapter protocol through the simulated arm, in one process and as a child process."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from agents.protocol import Adapter, AgentConfig, Outcome, Report
from agents.sim import Fault, SimArm, faults_from_config, learned_pose, parse_fault
from runtime.bus.config import BusConfig
from runtime.bus.messages import Command, Query
from runtime.bus.session import ZenohBus
from runtime.cli import main
from runtime.errors import ShopfloorError
from tests.support.notify import NotifySocket
from tests.support.processes import CELL, SHOPFLOOR, Monitor, endpoint, read_line, spawn, stop, wait_until


def command(action_id: str, action: str = "pick", duration: float = 1.0, **kw) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent="robot1",
                   action=action, args=["robot1", "base", "storage_1"], duration=duration,
                   **kw)


@pytest.fixture
def rig(bus_pair):
    """(monitor on the daemon's bus, a factory starting a SimArm on the agent's bus)."""
    daemon, agent_bus = bus_pair
    monitor = Monitor(daemon)
    arms: list[SimArm] = []

    def arm(**kw) -> SimArm:
        kw.setdefault("time_scale", 0.0)
        sim = SimArm(agent_bus, "robot1", kw.pop("heartbeat_period", 0.05), **kw)
        sim.start()
        arms.append(sim)
        return sim

    yield monitor, arm
    for sim in arms:
        sim.stop()


def test_a_command_goes_accepted_running_progress_succeeded(rig) -> None:
    monitor, arm = rig
    arm(time_scale=0.1)
    monitor.send(command("a1", duration=2.0))
    final = monitor.wait_final("a1")
    assert final.state == "succeeded" and final.plan_version == 1
    assert monitor.states("a1") == ["accepted", "running"] + ["progress"] * 4 + ["succeeded"]
    progress = [s.progress for s in monitor.statuses if s.state == "progress"]
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert any(b.busy == "a1" for b in monitor.beats), "heartbeats go on during the action"


def test_duplicate_command_runs_once_and_is_answered_from_the_record(rig) -> None:
    monitor, arm = rig
    arm()
    monitor.send(command("a1"))
    monitor.wait_final("a1")
    monitor.send(command("a1"))
    wait_until(lambda: monitor.states("a1").count("succeeded") == 2, 5.0, "re-sent status")
    assert monitor.states("a1").count("running") == 1


def test_commands_for_one_agent_run_one_at_a_time_in_order(rig) -> None:
    monitor, arm = rig
    arm(time_scale=0.05)
    for i in range(3):
        monitor.send(command(f"c{i}", duration=1.0))
    for i in range(3):
        monitor.wait_final(f"c{i}")
    lifecycle = [(s.action_id, s.state) for s in monitor.statuses
                 if s.state in ("running", "succeeded")]
    assert lifecycle == [(f"c{i}", st) for i in range(3) for st in ("running", "succeeded")]


def test_query_answers_last_known_state_or_unknown(rig) -> None:
    monitor, arm = rig
    arm()
    monitor.send(command("a1"))
    monitor.wait_final("a1")
    monitor.send(Query(cell=CELL, action_id="a1", plan_version=1, agent="robot1"))
    monitor.send(Query(cell=CELL, action_id="never", plan_version=1, agent="robot1"))
    wait_until(lambda: monitor.states("never"), 5.0, "answer for unknown action")
    assert monitor.states("never") == ["unknown"]
    wait_until(lambda: monitor.states("a1").count("succeeded") == 2, 5.0, "answer for a1")


def test_cooperate_as_lead_reports_the_learned_pose(rig) -> None:
    monitor, arm = rig
    arm()
    monitor.send(command("k1", action="cooperate", agents=["robot1", "human1"], role="lead",
                         details={"info": "assembly_pose", "location": "workspace"}))
    final = monitor.wait_final("k1")
    assert final.learned == [{"item": "assembly_pose", "value": learned_pose("workspace")}]
    assert len(final.learned[0]["value"]) == 7
    monitor.send(command("k2", action="cooperate", agents=["robot1", "human1"],
                         role="partner", details={"info": "assembly_pose"}))
    assert monitor.wait_final("k2").learned == []


def test_an_exception_in_execute_becomes_a_failed_status(bus_pair) -> None:
    daemon, agent_bus = bus_pair

    class Broken(Adapter):
        def execute(self, cmd: Command, report: Report) -> Outcome:
            if cmd.action_id == "boom":
                raise RuntimeError("gripper on fire")
            if cmd.action_id == "malformed":
                return Outcome(True, learned=[{"pose": [1, 2, 3]}])
            return Outcome(True)

    monitor = Monitor(daemon)
    with Broken(agent_bus, "robot1", 0.05):
        monitor.send(command("boom"))
        assert monitor.wait_final("boom").reason == "RuntimeError: gripper on fire"
        monitor.send(command("malformed"))
        malformed = monitor.wait_final("malformed")
        assert malformed.state == "failed" and "learned" in malformed.reason
        monitor.send(command("after"))
        assert monitor.wait_final("after").state == "succeeded", "adapter still alive"


def test_injected_failure(rig) -> None:
    monitor, arm = rig
    arm(faults=[Fault("fail", 2)])
    for i in (1, 2, 3):
        monitor.send(command(f"f{i}"))
    results = [monitor.wait_final(f"f{i}") for i in (1, 2, 3)]
    assert [r.state for r in results] == ["succeeded", "failed", "succeeded"]
    assert results[1].reason == "injected failure"


def test_injected_hang_never_finishes_but_keeps_heartbeating(rig) -> None:
    monitor, arm = rig
    sim = arm(faults=[Fault("hang", 1)])
    monitor.send(command("h1"))
    wait_until(lambda: "running" in monitor.states("h1"), 5.0, "running")
    beats = len(monitor.beats)
    time.sleep(0.4)
    assert monitor.states("h1") == ["accepted", "running"]
    assert len(monitor.beats) > beats and monitor.beats[-1].busy == "h1"
    sim.stop()
    assert monitor.wait_final("h1").reason == "adapter stopped"


def test_injected_crash_stops_everything(rig) -> None:
    monitor, arm = rig
    sim = arm(time_scale=0.1, faults=[Fault("crash", 1)])
    monitor.send(command("x1", duration=1.0))
    wait_until(lambda: sim.dead, 5.0, "the crash")
    time.sleep(0.2)
    beats = len(monitor.beats)
    assert not monitor.bus.wait_for_subscriber(monitor.bus.keys.cmd("robot1"), 0.3)
    monitor.send(Query(cell=CELL, action_id="x1", plan_version=1, agent="robot1"), wait=False)
    time.sleep(0.3)
    assert len(monitor.beats) == beats, "no heartbeats after a crash"
    assert monitor.states("x1") == ["accepted", "running"], "no status, no answer"


def test_injected_silence_completes_the_action_without_a_word(rig) -> None:
    monitor, arm = rig
    sim = arm(faults=[Fault("silent", 2)])
    monitor.send(command("s1"))
    monitor.wait_final("s1")
    monitor.send(command("s2"))
    wait_until(lambda: (st := sim.last_status("s2")) is not None and st.final, 5.0, "s2 done")
    beats = len(monitor.beats)
    time.sleep(0.3)
    assert monitor.states("s2") == [] and len(monitor.beats) == beats
    assert sim.last_status("s2").state == "succeeded"
    sim.unmute()
    monitor.send(Query(cell=CELL, action_id="s2", plan_version=1, agent="robot1"))
    assert monitor.wait_final("s2").state == "succeeded", "the record survives the silence"


def test_fault_specs_parse_and_bad_ones_are_refused() -> None:
    assert parse_fault("robot1:fail:2") == ("robot1", Fault("fail", 2))
    assert parse_fault(" human1 : silent : 10 ") == ("human1", Fault("silent", 10))
    for bad in ("robot1:fail", "robot1:explode:1", "robot1:fail:0", "robot1:fail:x", "a/b:fail:1"):
        with pytest.raises(ShopfloorError):
            parse_fault(bad)
    assert faults_from_config([{"kind": "hang", "at": 3}]) == [Fault("hang", 3)]
    with pytest.raises(ShopfloorError, match=r"faults\[0\]"):
        faults_from_config([{"kind": "hang"}])


# ---------------------------------------------------------------------- processes


def agent_config(tmp_path: Path, bus: dict, **extra) -> Path:
    path = tmp_path / "robot1.yaml"
    # Its own journal: the default one in the working tree would outlive the test.
    path.write_text(yaml.safe_dump({"cell": CELL, "agent": "robot1", "bus": bus,
                                    "heartbeat_period": 0.05, "time_scale": 0.0,
                                    "journal": "robot1.journal", **extra}))
    return path


def run_agent(path: Path, *args: str):
    proc = spawn([*SHOPFLOOR, "agent", "sim", "--config", str(path), *args])
    assert "ready" in read_line(proc, 30.0)
    return proc


@pytest.mark.slow
def test_sim_agent_process_peer_to_peer(tmp_path: Path, free_port, loopback_config) -> None:
    port = free_port()
    path = agent_config(tmp_path, {"mode": "peer", "connect": [endpoint(port)]},
                        faults=[{"kind": "fail", "at": 2}])
    with ZenohBus.open(loopback_config("peer", listen=[port]), CELL) as daemon:
        monitor = Monitor(daemon)
        proc = run_agent(path)
        try:
            monitor.send(command("p1"))
            monitor.send(command("p2"))
            assert monitor.wait_final("p1", 10.0).state == "succeeded"
            assert monitor.wait_final("p2", 10.0).reason == "injected failure"
            wait_until(lambda: monitor.beats, 5.0, "heartbeats from the process")
        finally:
            assert stop(proc) == 0, "SIGTERM ends the agent cleanly"


@pytest.mark.slow
def test_sim_agent_process_through_router_and_crash_exits(tmp_path: Path, router: str) -> None:
    path = agent_config(tmp_path, {"mode": "client", "connect": [router]})
    with ZenohBus.open(BusConfig(mode="client", connect=[router]), CELL) as daemon:
        monitor = Monitor(daemon)
        proc = run_agent(path, "--inject", "crash:2")
        try:
            monitor.send(command("r1"))
            assert monitor.wait_final("r1", 10.0).state == "succeeded"
            monitor.send(command("r2"))
            assert proc.wait(15.0) == 1, "a crashed agent process exits non-zero"
            assert monitor.states("r2") == ["accepted", "running"]
        finally:
            stop(proc)


def test_agent_command_reports_config_errors_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"cell": CELL, "agent": "robot1",
                                    "bus": {"mode": "peer", "connect": ["tcp/10.1.1.1:7447"]}}))
    proc = subprocess.run([*SHOPFLOOR, "agent", "sim", "--config", str(path)],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0 and "not on loopback" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_agent_command_needs_a_config(capsys: pytest.CaptureFixture) -> None:
    assert main(["agent", "sim"]) != 0
    assert "--config FILE is required" in capsys.readouterr().err


def test_agent_config_reads_a_bus_file_beside_it(tmp_path: Path) -> None:
    (tmp_path / "peer.json5").write_text("{ mode: 'peer', connect: ['tcp/127.0.0.1:7448'] }")
    path = tmp_path / "robot1.yaml"
    path.write_text("cell: c\nagent: robot1\nbus: peer.json5\nheartbeat_period: 0.2\n"
                    "time_scale: 0\n")
    conf = AgentConfig.load(path)
    assert (conf.bus.mode, conf.bus.connect) == ("peer", ["tcp/127.0.0.1:7448"])
    assert conf.heartbeat_period == 0.2 and conf.options == {"time_scale": 0}
    path.write_text("cell: c\nheartbeat_period: 0.2\n")
    with pytest.raises(ShopfloorError, match="agent: required"):
        AgentConfig.load(path)


def test_the_agent_is_a_notify_service(tmp_path: Path, free_port) -> None:
    """`shopfloor agent` under Type=notify: READY once it accepts commands, pings from its
    wait loop, STOPPING on SIGTERM."""
    sock = NotifySocket(str(tmp_path / "notify"))
    path = agent_config(tmp_path, {"mode": "peer", "listen": [endpoint(free_port())]})
    env = {**os.environ, "NOTIFY_SOCKET": sock.address, "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen([*SHOPFLOOR, "agent", "sim", "--config", str(path)], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        got = sock.until_pinged(proc)
        assert got and got[0].startswith("READY=1\nSTATUS=sim robot1"), got
        assert got.count("WATCHDOG=1") >= 3
        code, stopping = sock.terminate(proc)
        assert code == 0
        assert "STOPPING=1" in stopping
    finally:
        stop(proc)
        sock.close()
