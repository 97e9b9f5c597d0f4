"""A bounded loopback fuzz of the wire: hostile frames against ``vlasteer serve-vla`` and ``vlasteer proxy``.

Each server runs in its own subprocess (the real commands: serve-vla with the built-in VLA, the proxy
in front of it), so a crash is a dead process, not a dead test run. Every case runs against both.
After every case the suite checks, from outside, that the process under test

- is alive (a SIGSEGV or an OOM kill fails it);
- answers a fresh official ``openpi_client`` ``WebsocketClientPolicy`` with finite actions of the
  served shape within 10 s (a hang fails it);
- grew its RSS by at most twice the case's largest frame, plus ``RSS_SLACK`` for allocator noise.

The cases are those of issue 16: the ones that always passed (text frames, garbage, truncated
msgpack, wrong types and shapes, 50 MB images, half-open handshakes, clients vanishing mid-request,
20 concurrent clients, the API key) and the ones that did not (object arrays, non-numeric dtypes,
``np.void(N)`` amplification, NaN/Inf/1e38, plain HTTP GETs, long prompts, out-of-range seeds, frames
over the limit), plus msgpack headers that make the C unpacker pre-allocate.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import websockets
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from vlasteer.vlas.openpi import check_health
from vlasteer.vlas.openpi import make_tabletop_example
from vlasteer.vlas.openpi import protocol

pytestmark = [
    pytest.mark.slow,
    pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"),
]

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
KEY = "fuzz-key"
RSS_SLACK = 32 * 2**20  # bytes: allocator and interpreter noise a case may leave behind
HANG_S = 10.0
MB = 2**20


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _as_from_a_shell() -> None:
    """The child gets SIGINT back (a test run in the background inherits it ignored)."""
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args: list[str], port: int, log: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT / "src")]),
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    out = log.open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "vlasteer.cli", *args, "--port", str(port), "--api-key", KEY],
        env=env,
        stdout=out,
        stderr=subprocess.STDOUT,
        preexec_fn=_as_from_a_shell,
    )
    deadline = time.monotonic() + 180  # the built-in VLA loads MiniLM first: 40 s on a loaded 2-core box
    while not check_health(f"127.0.0.1:{port}", timeout_s=0.5):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"{args[0]} did not come up:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)
    return process


@dataclass
class Target:
    name: str
    process: subprocess.Popen
    port: int
    upstream: subprocess.Popen | None = None  # the proxy's serve-vla

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def processes(self) -> list[subprocess.Popen]:
        return [p for p in (self.process, self.upstream) if p is not None]


def _rss(process: subprocess.Popen) -> int:
    with open(f"/proc/{process.pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"process {process.pid} has no VmRSS: is it a zombie?")


def _reset_peak(process: subprocess.Popen) -> None:
    """Reset the process's peak RSS (VmHWM), so a case can bound what it costs at its worst."""
    with open(f"/proc/{process.pid}/clear_refs", "w") as refs:
        refs.write("5")


def _peak(process: subprocess.Popen) -> int:
    with open(f"/proc/{process.pid}/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"process {process.pid} has no VmHWM")


def _fds(process: subprocess.Popen) -> int:
    return len(os.listdir(f"/proc/{process.pid}/fd"))


def _observation(**overrides) -> dict:
    row = {key: value[0] for key, value in make_tabletop_example().items()}
    return row | {"prompt": "pick up the red cube"} | overrides


def _official_client_gets_an_action(target: Target) -> None:
    """A fresh official client, bounded by ``HANG_S``: finite actions of the served shape."""
    done: dict = {}

    def ask() -> None:
        try:
            client = WebsocketClientPolicy(target.url, api_key=KEY)
            meta = client.get_server_metadata()
            done["reply"] = client.infer(_observation())
            done["shape"] = (meta["action_horizon"], meta["action_dim"])
            client._ws.close()
        except Exception as err:  # reported below, in the test's thread
            done["error"] = err

    thread = threading.Thread(target=ask, daemon=True)
    thread.start()
    thread.join(HANG_S)
    assert not thread.is_alive(), f"{target.name} hung: no reply to a fresh client within {HANG_S} s"
    assert "error" not in done, f"{target.name} failed a fresh client: {done.get('error')!r}"
    actions = np.asarray(done["reply"]["actions"])
    assert actions.shape == done["shape"]
    assert np.isfinite(actions).all(), f"{target.name} answered non-finite actions"


@contextlib.contextmanager
def _connection(target: Target):
    ws = websockets.sync.client.connect(
        target.url,
        additional_headers=protocol.auth_header(KEY),
        open_timeout=HANG_S,
        **protocol.SOCKET_OPTIONS,
    )
    try:
        ws.recv(timeout=HANG_S)  # metadata
        yield ws
    finally:
        ws.close()


def _expect_error(target: Target, frame: bytes | str, *messages: str) -> None:
    """The openpi error: a text frame naming the problem, then a close with 1011."""
    with _connection(target) as ws:
        ws.send(frame)
        reply = ws.recv(timeout=HANG_S)
        assert isinstance(reply, str), (
            f"expected an error frame, got a reply: {msgpack_numpy.unpackb(reply)!r}"
        )
        assert any(m in reply for m in messages), reply
        with pytest.raises(websockets.ConnectionClosed):
            ws.recv(timeout=HANG_S)
        assert ws.protocol.close_rcvd.code == protocol.ERROR_CLOSE_CODE


def _pack(value: object) -> bytes:
    return msgpack.packb(value, default=msgpack_numpy.pack_array)


def _array_entry(dtype: str, data: bytes = b"A" * 8, shape: object = (1,)) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


# -- the cases: each does its hostile thing, asserts what the hostile client sees, returns its largest frame


def case_text_frame(t: Target) -> int:
    _expect_error(t, "hello, are you openpi?", "binary msgpack frame")
    return 32


def case_garbage(t: Target) -> int:
    frame = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    _expect_error(t, b"\xc1" + frame, "not msgpack")
    return len(frame)


def case_truncated_msgpack(t: Target) -> int:
    frame = msgpack_numpy.packb(_observation())
    _expect_error(t, frame[: len(frame) // 2], "not msgpack")
    return len(frame)


def case_wrong_types(t: Target) -> int:
    _expect_error(t, msgpack_numpy.packb([1, 2, 3]), "must be a msgpack dict")
    _expect_error(t, msgpack_numpy.packb(_observation(prompt=7)), "string 'prompt'")
    _expect_error(t, msgpack_numpy.packb(_observation(noise_seed=1.5)), "'noise_seed' must be an integer")
    return 30_000


def case_wrong_shapes(t: Target) -> int:
    _expect_error(t, msgpack_numpy.packb(_observation(state=np.zeros(3, np.float32))), "'state'] has shape")
    _expect_error(t, msgpack_numpy.packb(_observation(wrist_image=np.zeros((8, 8), np.uint8))), "wrist_image")
    return 30_000


def case_50mb_images(t: Target) -> int:
    big = np.zeros((4096, 4096, 3), np.uint8)  # 48 MiB each side of the limit's reach
    frame = msgpack_numpy.packb(_observation(agent_image=big))
    _expect_error(t, frame, "agent_image")
    return len(frame)


def case_half_open_handshakes(t: Target) -> int:
    socks = []
    for partial in (
        b"",
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n",
        b"GET / HTTP/1.1\r\nUpgrade: websocket\r\n",
    ):
        for _ in range(3):
            sock = socket.create_connection(("127.0.0.1", t.port), timeout=5)
            sock.sendall(partial)
            socks.append(sock)
    try:
        _official_client_gets_an_action(t)  # served while nine handshakes hang half open
    finally:
        for sock in socks:
            sock.close()
    return 100


def case_client_vanishes_mid_request(t: Target) -> int:
    for _ in range(5):
        with _connection(t) as ws:
            ws.send(msgpack_numpy.packb(_observation()))
            ws.socket.shutdown(socket.SHUT_RDWR)  # gone before the reply: no close frame, no goodbye
    return 30_000


def case_20_concurrent_clients(t: Target) -> int:
    def run(i: int) -> np.ndarray:
        client = WebsocketClientPolicy(t.url, api_key=KEY)
        try:
            return np.stack([client.infer(_observation(prompt=f"task {i % 4}"))["actions"] for _ in range(3)])
        finally:
            client._ws.close()

    with concurrent.futures.ThreadPoolExecutor(20) as pool:
        chunks = list(pool.map(run, range(20), timeout=60))
    assert all(np.isfinite(c).all() for c in chunks)
    return 30_000


def case_api_key(t: Target) -> int:
    for key in (None, "wrong", KEY[:-1], KEY + "x"):
        with pytest.raises(websockets.InvalidStatus) as info:
            WebsocketClientPolicy(t.url, api_key=key)
        assert info.value.response.status_code == 401
        del info
    return 100


def case_object_array(t: Target) -> int:
    # issue 16's SIGSEGV: eight attacker bytes read as a PyObject pointer (batcher and proxy alike).
    for key in ("evil", "state"):
        _expect_error(t, _pack(_observation(**{key: _array_entry("|O")})), "(kind 'O') is not allowed")
    return 30_000


def case_non_numeric_dtypes(t: Target) -> int:
    for dtype in ("|V8", "<c8", "|S8", "<U2", "<M8[s]", "<m8[s]", "f4,f4"):
        _expect_error(t, _pack(_observation(state=_array_entry(dtype))), "is not allowed")
    return 30_000


def case_void_scalar_amplification(t: Target) -> int:
    # 60 bytes that made np.void(200 MiB), copied twice by the server.
    entry = {b"__npgeneric__": True, b"data": 200 * MB, b"dtype": "V"}
    frame = msgpack.packb({"prompt": "x", "x": entry})
    for _ in range(3):
        _expect_error(t, frame, "(kind 'V') is not allowed")
    return len(frame)


def case_non_finite_state(t: Target) -> int:
    for value in (np.nan, np.inf, -np.inf):
        state = _observation()["state"].copy()
        state[2] = value
        _expect_error(t, msgpack_numpy.packb(_observation(state=state)), "'state' has NaN or infinite")
    # 1e38 is finite, but the VLA's output overflows to NaN: an error, never a reply.
    big = np.full(6, 1e38, np.float32)
    _expect_error(t, msgpack_numpy.packb(_observation(state=big)), "NaN or infinite actions", "has NaN")
    return 30_000


def case_plain_http_requests(t: Target) -> int:
    before = [_fds(p) for p in t.processes()]
    for i in range(30):  # with the right key, so that they pass the check that comes first
        request = urllib.request.Request(f"http://127.0.0.1:{t.port}/", headers=protocol.auth_header(KEY))
        if i % 3 == 0:
            request.add_header("Upgrade", "websocket")  # and some half-right upgrades: 400
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(request, timeout=5)
        assert info.value.code in (400, 426)  # never an open websocket
        info.value.close()
        del info
    time.sleep(0.5)
    after = [_fds(p) for p in t.processes()]
    assert all(a <= b + 4 for a, b in zip(after, before, strict=True)), f"fds {before} -> {after}: a leak"
    return 100


def case_long_prompts(t: Target) -> int:
    started = time.monotonic()
    for size in (2001, 2**20):
        _expect_error(t, msgpack_numpy.packb(_observation(prompt="x" * size)), "the limit is 2000")
    assert time.monotonic() - started < 5.0  # refused before the text encoder saw it
    return 2**20 + 30_000


def case_out_of_range_seed(t: Target) -> int:
    for seed in (2**64 - 1, 2**63):  # msgpack carries up to 2**64 - 1; int64 stops at 2**63 - 1
        _expect_error(t, msgpack_numpy.packb(_observation(noise_seed=seed)), "must fit in int64")
    return 30_000


def case_frame_over_the_limit(t: Target) -> int:
    frame = msgpack_numpy.packb(_observation(pad=np.zeros(65 * MB, np.uint8)))
    ws = websockets.sync.client.connect(
        t.url, additional_headers=protocol.auth_header(KEY), open_timeout=HANG_S, **protocol.SOCKET_OPTIONS
    )
    ws.recv(timeout=HANG_S)
    started = time.monotonic()
    with contextlib.suppress(websockets.ConnectionClosed, OSError):
        ws.send(frame)
    with pytest.raises(websockets.ConnectionClosed):
        ws.recv(timeout=HANG_S)
    assert time.monotonic() - started < HANG_S
    if ws.protocol.close_rcvd is not None:  # the close frame can be lost to the reset of a half-sent frame
        assert ws.protocol.close_rcvd.code == 1009  # message too big
    ws.close()
    return len(frame)


def case_malformed_arrays(t: Target) -> int:
    for entry, message in (
        (_array_entry("<f4", b"A" * 8, (2**40, 2**40)), "needs"),
        (_array_entry("<f4", b"A" * 7, (2,)), "needs 8 bytes"),
        (_array_entry("<f4", b"A" * 8, (-2,)), "non-negative"),
    ):
        _expect_error(t, _pack(_observation(state=entry)), message)
    return 30_000


def case_preallocating_msgpack_headers(t: Target) -> int:
    # Nested lists, each claiming 16000 entries: msgpack reserves each level's list before reading it
    # (address space, mostly untouched zero pages). Transient, so bound the peak, not what is left.
    frame = b"\x81\xa6prompt" + b"\xdc\x3e\x80" * 2000
    frame += b"\x00" * (16 * 2**10 - len(frame))
    before = _rss(t.process)
    _reset_peak(t.process)
    _expect_error(t, frame, "not msgpack")
    assert _peak(t.process) - before <= RSS_SLACK, f"peak RSS +{(_peak(t.process) - before) / MB:.0f} MiB"
    return len(frame)


CASES: dict[str, Callable[[Target], int]] = {
    name[len("case_") :]: fn for name, fn in sorted(globals().items()) if name.startswith("case_")
}


class Fleet:
    """The two servers under test; a case that killed one gets a fresh one for the next case."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.serve_port, self.proxy_port = _free_port(), _free_port()
        self.serve: subprocess.Popen | None = None
        self.proxy: subprocess.Popen | None = None

    def target(self, name: str) -> Target:
        if self.serve is None or self.serve.poll() is not None:
            self.serve = _start(["serve-vla"], self.serve_port, self.logs / "serve-vla.log")
            self._warm(Target("serve-vla", self.serve, self.serve_port))
        if name == "serve-vla":
            return Target(name, self.serve, self.serve_port)
        if self.proxy is None or self.proxy.poll() is not None:
            args = ["proxy", "--upstream", f"ws://127.0.0.1:{self.serve_port}", "--upstream-api-key", KEY]
            args += ["--steering", "steer_fakes:make_steering", "--log", str(self.logs / "proxy.jsonl")]
            self.proxy = _start(args, self.proxy_port, self.logs / "proxy.log")
            self._warm(Target("proxy", self.proxy, self.proxy_port))
        return Target(name, self.proxy, self.proxy_port, upstream=self.serve)

    @staticmethod
    def _warm(target: Target) -> None:
        # The text encoder loads, torch sizes its buffers for a full batch: not a case's growth.
        case_20_concurrent_clients(target)
        _official_client_gets_an_action(target)

    def close(self) -> None:
        for process in (self.proxy, self.serve):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    fleet = Fleet(tmp_path_factory.mktemp("wire_fuzz"))
    try:
        yield fleet
    finally:
        fleet.close()


@pytest.mark.parametrize("target_name", ["serve-vla", "proxy"])
@pytest.mark.parametrize("case", list(CASES))
def test_fuzz_case_leaves_the_server_healthy(fleet, target_name, case):
    target = fleet.target(target_name)
    rss_before = _rss(target.process)
    started = time.monotonic()
    frame_bytes = CASES[case](target)
    assert time.monotonic() - started < 60, f"case {case} took too long against {target.name}"
    for process in target.processes():
        assert process.poll() is None, f"{target.name} died with exit code {process.returncode}"
    _official_client_gets_an_action(target)
    growth = _rss(target.process) - rss_before
    assert growth <= 2 * frame_bytes + RSS_SLACK, (
        f"{target.name} grew its RSS by {growth / MB:.1f} MiB on a case whose largest frame is "
        f"{frame_bytes / MB:.2f} MiB"
    )
