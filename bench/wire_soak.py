"""Soak ``vlasteer serve-vla``: well-formed clients' latency with and without hostile clients beside them.

    python bench/wire_soak.py --json docs/results/wire_soak.json
    python bench/wire_soak.py --clients 20 --requests 100 --vla builtin

The server is the real command in its own process (the built-in VLA by default), so the clients'
threads do not share its interpreter. Each run sends ``--requests`` requests from each of
``--clients`` official ``openpi_client`` ``WebsocketClientPolicy`` clients, all at once, and times
each request. The hostile run adds ``--hostile`` clients that send malformed frames (object and void
arrays, NaN and 1e38 states, garbage, truncated msgpack, text frames, over-long prompts, out-of-range
seeds, wrong shapes, plain HTTP) at a tenth of the well-formed clients' request rate, reconnecting
after each close. Runs alternate baseline, hostile, baseline, hostile, ... (``--rounds``), so that
a drift in the machine's load hits both alike.

Reported per run: p50, p95 and max latency of the well-formed requests, and their errors (there
should be none); for the hostile clients, how many frames were answered with an error frame or a
close. The headline is the p95 ratio hostile / baseline with a bootstrap 95% interval (requests
resampled within each run). Target (issue 16): p95 within 1.5x.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import msgpack
import numpy as np
import websockets
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from vlasteer.config import write_json
from vlasteer.vlas.openpi import check_health
from vlasteer.vlas.openpi import make_tabletop_example
from vlasteer.vlas.openpi import protocol

ROOT = Path(__file__).resolve().parents[1]


def _observation(**overrides) -> dict:
    row = {key: value[0] for key, value in make_tabletop_example().items()}
    return row | {"prompt": "pick up the red cube"} | overrides


def _hostile_frames() -> list[tuple[str, bytes | str | None]]:
    """(name, frame) pairs; None means a plain HTTP request instead of a websocket frame."""
    obj = {b"__ndarray__": True, b"data": b"A" * 8, b"dtype": "|O", b"shape": [1]}
    void = {b"__npgeneric__": True, b"data": 200 * 2**20, b"dtype": "V"}
    valid = msgpack_numpy.packb(_observation())
    return [
        ("object array", msgpack.packb(_observation(state=obj), default=msgpack_numpy.pack_array)),
        ("void scalar", msgpack.packb({"prompt": "x", "x": void})),
        ("NaN state", msgpack_numpy.packb(_observation(state=np.full(6, np.nan, np.float32)))),
        ("1e38 state", msgpack_numpy.packb(_observation(state=np.full(6, 1e38, np.float32)))),
        ("garbage", b"\xc1" + os.urandom(2048)),
        ("truncated", valid[: len(valid) // 2]),
        ("text frame", "hello"),
        ("long prompt", msgpack_numpy.packb(_observation(prompt="x" * 2**20))),
        ("seed past int64", msgpack_numpy.packb(_observation(noise_seed=2**64 - 1))),
        ("wrong shape", msgpack_numpy.packb(_observation(state=np.zeros(3, np.float32)))),
        ("plain HTTP", None),
    ]


def _start_server(vla: str, port: int, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "vlasteer.cli", "serve-vla", "--vla", vla, "--port", str(port)],
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 180  # the built-in VLA loads MiniLM before it listens
    while not check_health(f"127.0.0.1:{port}", timeout_s=0.5):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise SystemExit(f"serve-vla did not come up:\n{log.read_text()[-2000:]}")
        time.sleep(0.2)
    return process


class _Counter:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.good = 0
        self.hostile = 0


def _well_formed(
    url: str, requests: int, counter: _Counter, out: list, errors: list, start: threading.Event
) -> None:
    try:
        client = WebsocketClientPolicy(url)
    except Exception as err:
        errors.append(f"connect: {type(err).__name__}: {err}")
        return
    start.wait()
    for i in range(requests):
        started = time.perf_counter()
        try:
            actions = np.asarray(client.infer(_observation(prompt=f"pick up the cube {i % 5}"))["actions"])
            if not np.isfinite(actions).all():
                errors.append("non-finite actions")
        except Exception as err:
            errors.append(f"{type(err).__name__}: {str(err)[-200:]}")
            return
        out.append(time.perf_counter() - started)
        with counter.lock:
            counter.good += 1
    client._ws.close()


def _hostile(
    url: str, port: int, counter: _Counter, done: threading.Event, outcomes: dict, lock: threading.Lock
) -> None:
    frames = _hostile_frames()
    k = 0
    while not done.is_set():
        with counter.lock:  # a tenth of the well-formed rate: one hostile frame per ten good requests
            allowed = counter.good // 10 > counter.hostile
            if allowed:
                counter.hostile += 1
        if not allowed:
            time.sleep(0.002)
            continue
        name, frame = frames[k % len(frames)]
        k += 1
        outcome = _send_hostile(url, port, frame)
        with lock:
            outcomes.setdefault(name, {}).setdefault(outcome, 0)
            outcomes[name][outcome] += 1


def _send_hostile(url: str, port: int, frame: bytes | str | None) -> str:
    if frame is None:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10)
            return "HTTP 200"
        except urllib.error.HTTPError as err:
            return f"HTTP {err.code}"
    try:
        with websockets.sync.client.connect(url, open_timeout=10, **protocol.SOCKET_OPTIONS) as ws:
            ws.recv(timeout=10)
            ws.send(frame)
            reply = ws.recv(timeout=10)
            return "error frame" if isinstance(reply, str) else "actions (!)"
    except websockets.ConnectionClosed as err:
        return f"closed {err.rcvd.code if err.rcvd else None}"
    except Exception as err:
        return f"{type(err).__name__}"


def _one_run(url: str, port: int, clients: int, requests: int, hostile: int) -> dict:
    counter = _Counter()
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[str] = []
    start, done = threading.Event(), threading.Event()
    outcomes: dict = {}
    lock = threading.Lock()
    good = [
        threading.Thread(
            target=_well_formed, args=(url, requests, counter, latencies[i], errors, start), daemon=True
        )
        for i in range(clients)
    ]
    bad = [
        threading.Thread(target=_hostile, args=(url, port, counter, done, outcomes, lock), daemon=True)
        for _ in range(hostile)
    ]
    for thread in good + bad:
        thread.start()
    time.sleep(1.0)  # every client connected before the clock starts
    started = time.perf_counter()
    start.set()
    for thread in good:
        thread.join(timeout=600)
    wall = time.perf_counter() - started
    done.set()
    for thread in bad:
        thread.join(timeout=30)
    ms = np.array([t for row in latencies for t in row]) * 1000.0
    return {
        "hostile_clients": hostile,
        "requests_done": int(ms.size),
        "errors": errors[:10],
        "error_count": len(errors),
        "wall_s": wall,
        "requests_per_s": ms.size / wall,
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
        "hostile_frames": counter.hostile,
        "hostile_outcomes": outcomes,
        "_ms": ms,
    }


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run(args: argparse.Namespace) -> dict:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    log = Path(args.log)
    server = _start_server(args.vla, port, log)
    url = f"ws://127.0.0.1:{port}"
    try:
        _one_run(url, port, args.clients, 5, 0)  # warm-up: the text encoder, a full batch's buffers
        rss_start = _rss_mb(server.pid)
        runs = []
        for r in range(args.rounds):
            for hostile in (0, args.hostile):
                result = _one_run(url, port, args.clients, args.requests, hostile)
                result["round"] = r
                runs.append(result)
                print(
                    f"round {r} hostile={hostile}: p50 {result['p50_ms']:.0f} ms, p95 {result['p95_ms']:.0f} ms, "
                    f"max {result['max_ms']:.0f} ms, {result['requests_per_s']:.0f} req/s, "
                    f"{result['error_count']} errors, {result['hostile_frames']} hostile frames",
                    flush=True,
                )
        alive = server.poll() is None
        rss_end = _rss_mb(server.pid) if alive else float("nan")
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
    base = np.concatenate([r["_ms"] for r in runs if r["hostile_clients"] == 0])
    hostile = np.concatenate([r["_ms"] for r in runs if r["hostile_clients"] > 0])
    rng = np.random.default_rng(0)
    ratios = [
        np.percentile(rng.choice(hostile, hostile.size), 95) / np.percentile(rng.choice(base, base.size), 95)
        for _ in range(2000)
    ]
    for r in runs:
        del r["_ms"]
    return {
        "what": "serve-vla soak: well-formed clients' latency without and with hostile clients at 1/10 of their rate",
        "command": "python bench/wire_soak.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared with other jobs)",
        "load_average_1min": os.getloadavg()[0],
        "vla": args.vla,
        "clients": args.clients,
        "requests_per_client": args.requests,
        "hostile_clients": args.hostile,
        "rounds": args.rounds,
        "server_alive_at_end": alive,
        "server_rss_mb": {"after_warm_up": rss_start, "at_end": rss_end},
        "baseline": _summary(base),
        "with_hostile": _summary(hostile),
        "p95_ratio_hostile_over_baseline": float(np.percentile(hostile, 95) / np.percentile(base, 95)),
        "p95_ratio_bootstrap_95ci": [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))],
        "target": "p95 ratio <= 1.5",
        "runs": runs,
    }


def _summary(ms: np.ndarray) -> dict:
    return {
        "requests": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vla", default="builtin", help="what serve-vla serves: builtin or module:factory")
    parser.add_argument("--clients", type=int, default=20, help="well-formed clients, all at once")
    parser.add_argument("--requests", type=int, default=100, help="requests per well-formed client per run")
    parser.add_argument("--hostile", type=int, default=2, help="hostile clients in the hostile runs")
    parser.add_argument("--rounds", type=int, default=1, help="baseline/hostile pairs, alternated")
    parser.add_argument("--log", default="/tmp/wire_soak_server.log", help="the server's output")
    parser.add_argument("--json", default=None, help="write the results here as JSON")
    args = parser.parse_args()
    result = run(args)
    for name in ("baseline", "with_hostile"):
        s = result[name]
        print(
            f"{name:<13} p50 {s['p50_ms']:7.1f} ms  p95 {s['p95_ms']:7.1f} ms  max {s['max_ms']:7.1f} ms  n={s['requests']}"
        )
    lo, hi = result["p95_ratio_bootstrap_95ci"]
    print(
        f"p95 ratio {result['p95_ratio_hostile_over_baseline']:.2f} (95% CI {lo:.2f}-{hi:.2f}); target <= 1.5"
    )
    if args.json:
        print(f"wrote {write_json(args.json, result)}")


if __name__ == "__main__":
    main()
