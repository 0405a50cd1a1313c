"""CLI commands of the service package: `edgeroute bridge` publishes where the service follows."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest

from service.cli import build_parser, main
from service.commands.bridge import bridge_namespace

BRIDGE = ["bridge", "--scenario", "scenarios/default", "--period", "morning"]


@pytest.fixture
def no_namespace_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.delenv("EDGEROUTE_STATE_NAMESPACE", raising=False)
    return monkeypatch


def parse(*extra: str) -> argparse.Namespace:
    return build_parser().parse_args([*BRIDGE, *extra])


def test_bridge_namespace_defaults_to_the_services_setting(no_namespace_env: pytest.MonkeyPatch) -> None:
    assert parse().namespace is None
    assert bridge_namespace(parse()) == "default"
    no_namespace_env.setenv("EDGEROUTE_STATE_NAMESPACE", "node-7")
    assert bridge_namespace(parse()) == "node-7"  # what Settings().state_namespace reads
    assert bridge_namespace(parse("--namespace", "other.ns")) == "other.ns"  # the flag wins


def test_bridge_refuses_a_namespace_the_service_could_not_follow(no_namespace_env: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("a:b", "has space", ""):
        with pytest.raises(SystemExit) as caught:
            parse("--namespace", bad)
        assert caught.value.code == 2
        assert "--namespace" in capsys.readouterr().err
    no_namespace_env.setenv("EDGEROUTE_STATE_NAMESPACE", "a:b")
    # A bad setting is one line and exit 2, before SUMO is started.
    assert main([*BRIDGE, "--redis", "redis://127.0.0.1:1/0"]) == 2
    assert "EDGEROUTE_STATE_NAMESPACE" in capsys.readouterr().err


def test_bridge_publishes_under_the_namespace(no_namespace_env: pytest.MonkeyPatch, default_scenario_dir: Path) -> None:
    import simulator_bridge.publisher
    import simulator_bridge.redis_client
    import simulator_bridge.simulation

    buses: list[Any] = []

    class FakeSimulation:
        def __init__(self, *args: Any, **kwargs: Any) -> None: ...

        def __enter__(self) -> "FakeSimulation":
            return self

        def __exit__(self, *exc: object) -> None: ...

    class FakePublisher:
        def __init__(self, simulation: Any, bus: Any, **kwargs: Any) -> None:
            buses.append(bus)

        def run(self, **kwargs: Any) -> None: ...

    no_namespace_env.setattr(simulator_bridge.simulation, "Simulation", FakeSimulation)
    no_namespace_env.setattr(simulator_bridge.publisher, "StatePublisher", FakePublisher)
    no_namespace_env.setattr(simulator_bridge.redis_client, "connect", lambda url: object())
    no_namespace_env.setenv("EDGEROUTE_STATE_NAMESPACE", "node-7")
    argv = ["bridge", "--scenario", str(default_scenario_dir), "--period", "morning", "--redis", "redis://127.0.0.1:1/0"]
    assert main(argv) == 0
    assert main([*argv, "--namespace", "flagged"]) == 0
    assert [bus.namespace for bus in buses] == ["node-7", "flagged"]
    assert buses[0].latest_key == "edgeroute:node-7:state:latest"
