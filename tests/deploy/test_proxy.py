"""The steering proxy, driven by the official openpi client against a ``serve-vla``-style upstream
(``PolicyServer`` over a VLA that echoes the prompt it saw into its actions). All loopback, bounded."""

from __future__ import annotations

import json
import signal
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import websockets
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from steer_fakes import EchoPromptVLA
from steer_fakes import FakeLFP
from steer_fakes import libero_request
from steer_fakes import prompt_code

from vlasteer.deploy.lfp_view import lfp_view
from vlasteer.deploy.proxy import SteeringProxy
from vlasteer.deploy.proxy_config import ProxyConfig
from vlasteer.deploy.proxy_config import load_steering
from vlasteer.deploy.proxy_session import EPISODE_START_KEY
from vlasteer.errors import ConfigError
from vlasteer.vlas.openpi.server import PolicyServer


def _gate(observations, tasks):
    """Refuse the one task named "refuse me"; steer every other one."""
    _gate.calls += 1
    return [t != "refuse me" for t in tasks]


_gate.calls = 0


@pytest.fixture
def upstream():
    vla = EchoPromptVLA()
    with PolicyServer(vla, port=0) as server:
        server.vla = vla
        yield server


def _proxy(upstream_url: str, tmp_path, lfp=None, gate=_gate, **kw) -> SteeringProxy:
    cfg = ProxyConfig(
        upstream=upstream_url, port=0, steering="steer_fakes:make_steering", log=tmp_path / "log.jsonl", **kw
    )
    return SteeringProxy(cfg, lfp or FakeLFP(), gate).start()


def _log(tmp_path) -> list[dict]:
    return [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]


def _code(reply) -> float:
    actions = np.asarray(reply["actions"])
    assert np.all(actions == actions.flat[0])
    return float(actions.flat[0])


def test_rewrites_the_prompt_and_returns_the_upstream_reply(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        assert client.get_server_metadata() == upstream.metadata  # relayed unchanged
        reply = client.infer(libero_request("put the bowl on the plate", x=3.0))
        assert _code(reply) == prompt_code("steer: put the bowl on the plate @3")
        assert upstream.vla.prompts_seen == ["steer: put the bowl on the plate @3"]
        assert np.asarray(reply["actions"]).shape == (10, 7)
        assert "server_timing" in reply
        assert "policy_timing" in reply
        timing = reply["proxy_timing"]
        assert timing["steered"] is True
        assert timing["decision"] is True
        assert timing["total_ms"] >= timing["upstream_ms"] >= 0
    finally:
        proxy.stop()


def test_refused_episode_forwards_the_original_prompt(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        for _ in range(3):
            assert _code(client.infer(libero_request("refuse me"))) == prompt_code("refuse me")
        log = _log(tmp_path)
        assert [e["decision"] for e in log] == [False] * 3
        assert [e["prompt_out"] for e in log] == ["refuse me"] * 3
        assert [e["step"] for e in log] == [0, 1, 2]
    finally:
        proxy.stop()


def test_episode_boundaries_explicit_field_and_prompt_change(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        before = _gate.calls
        client.infer(libero_request("stack the blocks"))
        client.infer(libero_request("stack the blocks"))
        assert _gate.calls == before + 1  # decided once per episode
        client.infer(libero_request("stack the blocks", **{EPISODE_START_KEY: True}))
        client.infer(libero_request("refuse me"))  # prompt change: a new episode
        assert _gate.calls == before + 3
        log = _log(tmp_path)
        assert [e["episode_start"] for e in log] == [True, False, True, True]
        assert [e["step"] for e in log] == [0, 1, 0, 0]
        assert len({e["episode"] for e in log}) == 3
    finally:
        proxy.stop()


def test_lfp_throwing_forwards_the_original_prompt_and_logs_why(upstream, tmp_path):
    lfp = FakeLFP()
    lfp.fail = True
    proxy = _proxy(upstream.url, tmp_path, lfp=lfp)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        reply = client.infer(libero_request("open the drawer"))
        assert _code(reply) == prompt_code("open the drawer")
        (entry,) = _log(tmp_path)
        assert entry["prompt_out"] == "open the drawer"
        assert entry["steered"] is False
        assert "fake LFP crashed" in entry["fallback"]
    finally:
        proxy.stop()


def test_lfp_hanging_past_its_budget_forwards_the_original_prompt_in_time(upstream, tmp_path):
    lfp = FakeLFP()
    lfp.hang = threading.Event()
    proxy = _proxy(upstream.url, tmp_path, lfp=lfp, budget_ms=150)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        for _ in range(3):
            t0 = time.perf_counter()
            reply = client.infer(libero_request("open the drawer"))
            assert time.perf_counter() - t0 < 1.0
            assert _code(reply) == prompt_code("open the drawer")
        assert all("timeout" in e["fallback"] for e in _log(tmp_path))
    finally:
        lfp.hang.set()
        proxy.stop()


def test_upstream_down_is_a_clear_error_and_healthz_says_so(tmp_path):
    dead = PolicyServer(EchoPromptVLA(), port=0).start()
    url = dead.url
    dead.stop()  # nothing listens on that port now
    proxy = _proxy(url, tmp_path, connect_timeout_s=1.0)
    try:
        with pytest.raises(websockets.InvalidStatus) as info:
            WebsocketClientPolicy(host=proxy.url)
        assert info.value.response.status_code == 503
        assert b"unreachable" in info.value.response.body
        del info  # the exception holds the refused client socket open
        health = proxy.url.replace("ws://", "http://") + "/healthz"
        with pytest.raises(urllib.error.HTTPError) as h:
            urllib.request.urlopen(health, timeout=5)
        assert h.value.code == 503
    finally:
        proxy.stop()


def test_upstream_dying_mid_session_reaches_the_client_as_an_openpi_error(tmp_path):
    server = PolicyServer(EchoPromptVLA(), port=0).start()
    proxy = _proxy(server.url, tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        client.infer(libero_request("go"))
        server.stop()
        with pytest.raises((RuntimeError, websockets.ConnectionClosed), match=r"upstream|closed"):
            client.infer(libero_request("go"))
    finally:
        proxy.stop()
        server.stop()


def test_healthz_reports_a_healthy_upstream(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path, api_key="secret")
    try:
        health = proxy.url.replace("ws://", "http://") + "/healthz"
        with urllib.request.urlopen(health, timeout=5) as response:  # open without the key
            assert response.status == 200
            assert b"healthy" in response.read()
    finally:
        proxy.stop()


def test_api_key(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path, api_key="secret")
    try:
        with pytest.raises(websockets.InvalidStatus) as info:
            WebsocketClientPolicy(host=proxy.url)
        assert info.value.response.status_code == 401
        with pytest.raises(websockets.InvalidStatus):
            WebsocketClientPolicy(host=proxy.url, api_key="wrong")
        client = WebsocketClientPolicy(host=proxy.url, api_key="secret")
        assert _code(client.infer(libero_request("go"))) == prompt_code("steer: go @0")
    finally:
        proxy.stop()


def test_a_client_disconnecting_mid_episode_does_not_stop_the_others(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        a = WebsocketClientPolicy(host=proxy.url)
        b = WebsocketClientPolicy(host=proxy.url)
        a.infer(libero_request("task a", x=1.0))
        a._ws.close()  # the robot process dies mid-episode
        for step in range(3):
            assert _code(b.infer(libero_request("task b", x=step))) == prompt_code(f"steer: task b @{step}")
        c = WebsocketClientPolicy(host=proxy.url)  # and new robots still connect
        assert _code(c.infer(libero_request("task c", x=2.0))) == prompt_code("steer: task c @2")
        log = _log(tmp_path)
        assert {e["connection"] for e in log} == {1, 2, 3}
        assert all(e["episode_start"] for e in log if e["connection"] != 2)
    finally:
        proxy.stop()


def test_jsonl_log_has_one_line_per_request_with_decision_and_prompts(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        client.infer(libero_request("sort the cubes", x=1.0))
        client.infer(libero_request("sort the cubes", x=2.0))
    finally:
        proxy.stop()
    log = _log(tmp_path)
    assert len(log) == 2
    for e, x in zip(log, (1, 2), strict=True):
        assert e["prompt_in"] == "sort the cubes"
        assert e["prompt_out"] == f"steer: sort the cubes @{x}"
        assert e["decision"] is True
        assert e["steered"] is True
        assert e["fallback"] is None
        assert e["connection"] == 1
        assert e["episode"] == 1
        assert e["steer_ms"] >= 0
        assert e["upstream_ms"] >= 0
        assert e["total_ms"] >= e["upstream_ms"]


def test_lfp_view_maps_the_openpi_layouts():
    view = lfp_view(libero_request("x", x=4.0))
    assert view["agent_image"].shape == (1, 32, 32, 3)
    assert view["state"][0, 0] == 4.0
    droid = {
        "observation/exterior_image_1_left": np.zeros((16, 16, 3), np.uint8),
        "observation/wrist_image_left": np.zeros((16, 16, 3), np.uint8),
        "observation/joint_position": np.arange(7, dtype=np.float32),
        "observation/gripper_position": np.array([0.5], np.float32),
        "prompt": "x",
    }
    view = lfp_view(droid)
    assert view["wrist_image"].shape == (1, 16, 16, 3)
    assert view["state"].shape == (1, 8)
    # a client cannot say what the LFP said last, nor which view was the first: either would move the gate's ψ at o_0
    first = np.ones((16, 16, 3), np.uint8)
    view = lfp_view({**droid, "previous_line": np.array("pick up the bowl"), "initial_agent_image": first})
    assert "previous_line" not in view
    assert "initial_agent_image" not in view


def test_config_errors_and_factory_loading():
    with pytest.raises(ConfigError, match="needs an LFP"):
        ProxyConfig()
    with pytest.raises(ConfigError, match="module:factory"):
        ProxyConfig(steering="nonsense")
    lfp, gate = load_steering(ProxyConfig(steering="steer_fakes:make_steering", log=None))
    assert isinstance(lfp, FakeLFP)
    assert gate(None, ["a", "b"]) == [True, True]


def test_run_directory_names_the_missing_stage(tmp_path):
    from vlasteer.errors import VlasteerError

    cfg = ProxyConfig(run=tmp_path, log=None)
    with pytest.raises(VlasteerError, match="vlasteer rft"):
        load_steering(cfg)
    (tmp_path / "checkpoints" / "rft").mkdir(parents=True)
    (tmp_path / "head").mkdir()
    (tmp_path / "head" / "head.pt").touch()
    with pytest.raises(VlasteerError, match="vlasteer calibrate"):
        cfg.paths()
    assert ProxyConfig(run=tmp_path, variant="RFT", log=None).paths()[2] is None
    with pytest.raises(ConfigError, match="one of"):
        ProxyConfig(run=tmp_path, lfp=tmp_path)


def test_cli_registers_the_proxy():
    from vlasteer.cli import COMMANDS

    assert COMMANDS["proxy"][0] == "vlasteer.deploy.proxy"


def test_async_mode_never_waits_for_the_lfp(upstream, tmp_path):
    lfp = FakeLFP(latency_s=0.3)
    proxy = _proxy(upstream.url, tmp_path, lfp=lfp, mode="async")
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        t0 = time.perf_counter()
        first = client.infer(libero_request("wipe the table", x=1.0))
        assert time.perf_counter() - t0 < 0.25  # the LFP takes 0.3 s; the request does not wait for it
        assert _code(first) == prompt_code("wipe the table")  # the instruction until the first ℓ arrives
        time.sleep(0.6)
        later = client.infer(libero_request("wipe the table", x=2.0))
        assert _code(later) == prompt_code("steer: wipe the table @1")  # ℓ from the observation it was handed
    finally:
        proxy.stop()


def test_cli_serves_until_interrupted(upstream, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": f"{here}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    log = tmp_path / "cli.jsonl"
    cmd = [sys.executable, "-m", "vlasteer.cli", "proxy", "--upstream", upstream.url, "--port", "0"]
    cmd += ["--steering", "steer_fakes:make_steering", "--log", str(log)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_as_from_a_shell
    )
    try:
        line = proc.stdout.readline()  # "vlasteer proxy: ws://127.0.0.1:PORT -> ..."
        assert line.startswith("vlasteer proxy: ws://127.0.0.1:"), line + proc.stderr.read()
        url = line.split()[2]
        client = WebsocketClientPolicy(host=url)
        assert _code(client.infer(libero_request("go", x=5.0))) == prompt_code("steer: go @5")
        client._ws.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)  # ~2 s on an idle machine; a loaded 2-core CI box is far slower
    assert proc.returncode == 0
    assert json.loads(log.read_text().splitlines()[0])["prompt_out"] == "steer: go @5"


def _as_from_a_shell() -> None:
    """The child starts with SIGINT deliverable, as from a terminal, whatever the test process's signal state."""
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_cp_gate_psi_and_decision_are_logged_per_connection(upstream, tmp_path):
    from steer_fakes import PsiHead

    from vlasteer.calibration import ImprovementGate
    from vlasteer.thresholds import Threshold

    lfp = FakeLFP()
    gate = ImprovementGate(lfp.features, PsiHead(), Threshold(q_hat=0.5, method="conformal", alpha=0.1))
    proxy = _proxy(upstream.url, tmp_path, lfp=lfp, gate=gate)
    try:
        low = WebsocketClientPolicy(host=proxy.url)
        high = WebsocketClientPolicy(host=proxy.url)
        assert _code(low.infer(libero_request("pick", x=0.2))) == prompt_code("pick")  # ψ = 0.2 < q̂
        assert _code(high.infer(libero_request("pick", x=0.9))) == prompt_code("steer: pick @0.9")
    finally:
        proxy.stop()
    by_connection = {e["connection"]: e for e in _log(tmp_path)}
    assert by_connection[1]["psi"] == pytest.approx(0.2)
    assert by_connection[1]["decision"] is False
    assert by_connection[2]["psi"] == pytest.approx(0.9)
    assert by_connection[2]["decision"] is True
