"""Round-trip latency and throughput of the openpi backend over loopback, with a zero-cost VLA.

    python bench/openpi_roundtrip.py --json docs/results/openpi_roundtrip.json

What it isolates: the wire (msgpack-numpy, websockets, the adapter's image transform, the
client's connection pool and the server's micro-batching), not a model. The served VLA returns a
constant (B, H, A) chunk instantly. Each row: an adapter, B observations per ``infer`` call, the
client's pool size, and the measured ms per call, observations/s and the mean server micro-batch.
Rows for openpi's official ``WebsocketClientPolicy`` (one connection, B = 1, the request adapted
beforehand, so only the wire is timed) are the reference.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from tqdm import tqdm

from vlasteer.config import write_json
from vlasteer.vla import VLAMetadata
from vlasteer.vlas.openpi import OpenPIClientConfig
from vlasteer.vlas.openpi import OpenPIVLA
from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import get_adapter


class ConstantVLA:
    """Answers instantly with zeros: the benchmark measures the plumbing, not a model."""

    def __init__(self, horizon: int = 10, dim: int = 7) -> None:
        self._metadata = VLAMetadata(action_horizon=horizon, action_dim=dim, replan_steps=5)

    @property
    def metadata(self) -> VLAMetadata:
        return self._metadata

    def infer(self, observations, prompts, noise_seeds=None) -> np.ndarray:
        meta = self._metadata
        return np.zeros((len(prompts), meta.action_horizon, meta.action_dim), np.float32)


def _time_calls(call, seconds: float, min_calls: int = 5) -> list[float]:
    call()  # warm-up: connections opened, pools started
    times = []
    deadline = time.perf_counter() + seconds
    while len(times) < min_calls or time.perf_counter() < deadline:
        started = time.perf_counter()
        call()
        times.append(time.perf_counter() - started)
    return times


def run(seconds: float) -> dict:
    cases = [
        ("tabletop", 1, 1),
        ("tabletop", 16, 1),
        ("tabletop", 16, 4),
        ("tabletop", 64, 4),
        ("tabletop", 64, 8),
        ("libero", 1, 1),
        ("libero", 16, 4),
    ]
    rows = []
    with PolicyServer(ConstantVLA(), port=0, batch_wait_ms=1.0) as server:
        official = WebsocketClientPolicy("127.0.0.1", server.port)
        for adapter_name in ("tabletop", "libero"):
            adapter = get_adapter(adapter_name)
            (request,) = adapter.to_requests(adapter.make_example(1), ["pick up the bowl"])
            times = _time_calls(lambda: official.infer(request), seconds)  # noqa: B023
            rows.append(
                _row("official WebsocketClientPolicy", f"{adapter_name} (pre-adapted)", 1, 1, times, [])
            )
        official._ws.close()
        for adapter_name, batch, connections in tqdm(cases, desc="openpi round trip"):
            config = OpenPIClientConfig(url=server.url, adapter=adapter_name, num_connections=connections)
            with OpenPIVLA(config) as client:
                obs = client.adapter.make_example(batch)
                prompts = ["pick up the bowl"] * batch
                before = len(server.batch_sizes)
                times = _time_calls(lambda: client.infer(obs, prompts), seconds)  # noqa: B023
                sizes = server.batch_sizes[before:]
            rows.append(_row("vlasteer OpenPIVLA", adapter_name, batch, connections, times, sizes))
    return {
        "what": "openpi protocol round trip over loopback, zero-cost VLA (plumbing only)",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared with other jobs)",
        "load_average_1min": os.getloadavg()[0],
        "seconds_per_case": seconds,
        "rows": rows,
    }


def _row(
    client: str, adapter: str, batch: int, connections: int, times: list[float], sizes: list[int]
) -> dict:
    ms = statistics.median(times) * 1000.0
    return {
        "client": client,
        "adapter": adapter,
        "batch": batch,
        "connections": connections,
        "calls": len(times),
        "median_ms_per_call": ms,
        "p90_ms_per_call": float(np.percentile(times, 90) * 1000.0),
        "observations_per_s": batch / (ms / 1000.0),
        "mean_server_batch": float(np.mean(sizes)) if sizes else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per case")
    parser.add_argument("--json", default=None, help="write the results here as JSON")
    args = parser.parse_args()
    result = run(args.seconds)
    header = f"{'client':<31} {'adapter':<21} {'B':>3} {'conn':>4} {'ms/call':>8} {'p90 ms':>7} {'obs/s':>8} {'srv batch':>9}"
    print(header)
    print("-" * len(header))
    for r in result["rows"]:
        batch = f"{r['mean_server_batch']:.1f}" if r["mean_server_batch"] is not None else "-"
        print(
            f"{r['client']:<31} {r['adapter']:<21} {r['batch']:>3} {r['connections']:>4} "
            f"{r['median_ms_per_call']:>8.2f} {r['p90_ms_per_call']:>7.2f} {r['observations_per_s']:>8.0f} {batch:>9}"
        )
    if args.json:
        print(f"wrote {write_json(args.json, result)}")


if __name__ == "__main__":
    main()
