"""What the web port costs against the gRPC port: the same calls, the same learner, both ports.

Starts a real learner on 127.0.0.1 (runs in threads, one torch thread) with ``--runs`` finished
runs, then times ``--calls`` ``GetRun`` and ``ListRuns`` calls through the gRPC stubs, through
the Connect port in JSON and in binary protobuf (one keep-alive HTTP/1.1 connection, as a browser
holds), and the time from opening a ``WatchRun`` to its first event on each port, in A/B/A order
(gRPC, Connect, gRPC again). Prints one JSON object of medians and 95th percentiles (ms); figures,
not assertions::

    python benchmarks/web_port.py --calls 300 --out docs/bench/NAME.json
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import platform
import statistics
import struct
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _stats(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    return {
        "median_ms": round(statistics.median(ordered) * 1e3, 3),
        "p95_ms": round(ordered[int(0.95 * (len(ordered) - 1))] * 1e3, 3),
    }


def _timed(call: Callable[[], Any], n: int) -> list[float]:
    out = []
    for _ in range(n):
        start = time.perf_counter()
        call()
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=300, help="calls of each kind on each port (default: 300)")
    parser.add_argument("--runs", type=int, default=3, help="finished runs the learner holds (default: 3)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args()

    import grpc
    import h5py
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
    from services.learner.server import serve

    tmp = Path(tempfile.mkdtemp(prefix="a2pr-web-bench-"))
    rng = np.random.default_rng(0)
    with h5py.File(tmp / "bench.hdf5", "w") as f:
        f["observations"] = rng.normal(size=(600, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(600, 3)).astype(np.float32)
        f["rewards"] = rng.normal(size=600).astype(np.float32)
        f["terminals"] = np.zeros(600, dtype=bool)
        f["timeouts"] = np.arange(600) % 50 == 49
    server = serve(port=0, root_dir=tmp / "root", metrics_port=None, data_dir=tmp, web_port=0)
    channel = grpc.insecure_channel(server.address)
    stub = learner_pb2_grpc.LearnerStub(channel)
    try:
        run_id = ""
        for seed in range(args.runs):
            spec = telemetry_pb2.TrainingSpec(
                algorithm="a2pr", task="hopper-random", dataset="bench.hdf5", steps=10, seed=seed, checkpoint_every=10
            )
            spec.overrides.update({"batch_size": 32})
            run_id = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=spec), timeout=60).run_id
            for _ in stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run_id), timeout=300):
                pass
        assert server.web_server is not None
        conn = http.client.HTTPConnection("127.0.0.1", server.web_server.port, timeout=60)

        def connect(method: str, body: bytes, content_type: str) -> bytes:
            conn.request("POST", f"/a2pr.v1.Learner/{method}", body, {"Content-Type": content_type})
            response = conn.getresponse()
            data = response.read()
            assert response.status == 200, (response.status, data[:200])
            return data

        get = learner_pb2.GetRunRequest(run_id=run_id)
        listing = learner_pb2.ListRunsRequest()
        get_json, list_json = json.dumps({"runId": run_id}).encode(), b"{}"

        def watch_grpc() -> None:
            events = stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run_id), timeout=60)
            next(events)
            events.cancel()

        def watch_connect() -> None:
            body = json.dumps({"runId": run_id}).encode()
            one = http.client.HTTPConnection("127.0.0.1", server.web_server.port, timeout=60)
            one.request(
                "POST",
                "/a2pr.v1.Learner/WatchRun",
                struct.pack(">BI", 0, len(body)) + body,
                {"Content-Type": "application/connect+json"},
            )
            response = one.getresponse()
            _, length = struct.unpack(">BI", response.read(5))
            response.read(length)
            one.close()

        def grpc_round() -> dict[str, list[float]]:
            return {
                "GetRun": _timed(lambda: stub.GetRun(get, timeout=60), args.calls),
                "ListRuns": _timed(lambda: stub.ListRuns(listing, timeout=60), args.calls),
                "WatchRun first event": _timed(watch_grpc, max(10, args.calls // 10)),
            }

        first = grpc_round()
        web = {
            "GetRun json": _timed(lambda: connect("GetRun", get_json, "application/json"), args.calls),
            "GetRun proto": _timed(lambda: connect("GetRun", get.SerializeToString(), "application/proto"), args.calls),
            "ListRuns json": _timed(lambda: connect("ListRuns", list_json, "application/json"), args.calls),
            "WatchRun first event": _timed(watch_connect, max(10, args.calls // 10)),
        }
        again = grpc_round()
        conn.close()
        result = {
            "what": "learner web port (Connect over cheroot) against its gRPC port, same learner, same calls",
            "command": f"python benchmarks/web_port.py --calls {args.calls} --runs {args.runs}",
            "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
            "runs_held": args.runs,
            "grpc": {k: _stats(v) for k, v in first.items()},
            "connect": {k: _stats(v) for k, v in web.items()},
            "grpc_again": {k: _stats(v) for k, v in again.items()},
        }
        text = json.dumps(result, indent=2)
        print(text)
        if args.out is not None:
            args.out.write_text(text + "\n")
    finally:
        channel.close()
        server.stop()


if __name__ == "__main__":
    main()
