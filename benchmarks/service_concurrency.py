"""Throughput and latency of `semloc serve --max-concurrent N` under concurrent clients.

    python benchmarks/service_concurrency.py --map outputs/map-poses/map-small --small-dir outputs/map-poses/benchmark-small
    python benchmarks/service_concurrency.py --map MAP --photo a.jpg --photo b.jpg --concurrency 1,2,4 --clients 4 --requests 16

For each N a fresh `semloc serve` process starts (no `--threads`: the service's thread policy gives
each of the N workers cores ÷ N torch threads), answers one warm-up request, then ``--clients``
threads send ``--requests`` photos in all (round robin over the photos) as fast as they are answered.
Reported per N: wall time, throughput (photos/s), p50 and p95 request latency, whether every answer
equals the serial answer (the same photo POSTed alone to the same service before the concurrent run:
concurrency changes nothing), and whether it equals the N = 1 service's answer (it may not: N workers
get cores ÷ N torch threads each, and fewer threads round the network's sums differently). Records
are compared without their timings. ``--src DIR`` runs another source
tree (e.g. a worktree of an earlier commit) for a before/after comparison in one invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Service:
    """A `semloc serve` process on a free localhost port, stopped on exit."""

    def __init__(self, map_dir: Path, max_concurrent: int, queue: int, src: Path, work: Path):
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        work.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "semloc.cli", "-q", "serve", "--map", str(map_dir), "--port", str(self.port)]
        cmd += ["--max-concurrent", str(max_concurrent), "--queue", str(queue), "--temp-dir", str(work / "temp")]
        env = {**os.environ, "PYTHONPATH": str(src)}
        env.pop("OMP_NUM_THREADS", None)
        self.log = open(work / f"serve-{max_concurrent}.log", "wb")  # noqa: SIM115 - closed in __exit__
        self.proc = subprocess.Popen(cmd, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    def __enter__(self) -> Service:
        import httpx

        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"semloc serve exited with {self.proc.returncode}: see {self.log.name}")
            try:
                if httpx.get(self.base + "/health", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)

    def __exit__(self, *exc: object) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(120)
        self.log.close()

    def localize(self, photo: Path, intrinsics: dict | None) -> tuple[dict, float]:
        import httpx

        data = {"intrinsics": json.dumps(intrinsics)} if intrinsics is not None else {}
        t0 = time.perf_counter()
        res = httpx.post(
            self.base + "/localize", files={"image": (photo.name, photo.read_bytes())}, data=data, timeout=900
        )
        dt = time.perf_counter() - t0
        if res.status_code != 200:
            raise SystemExit(f"POST /localize {photo.name}: {res.status_code} {res.text}")
        rec = res.json()
        rec.pop("timings", None)
        return rec, dt


def run_level(
    svc: Service, jobs: list[tuple[Path, dict | None]], clients: int
) -> tuple[list[dict], list[float], float]:
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        out = list(pool.map(lambda job: svc.localize(*job), jobs))
    return [r for r, _ in out], [dt for _, dt in out], time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True)
    parser.add_argument("--photo", type=Path, action="append", default=[], help="a photo to send (repeatable)")
    parser.add_argument("--small-dir", type=Path, help="the small benchmark: its first --small-queries queries")
    parser.add_argument("--small-queries", type=int, default=4)
    parser.add_argument("--concurrency", default="1,2,4")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=16)
    parser.add_argument("--src", type=Path, default=ROOT / "src", help="source tree to run (PYTHONPATH)")
    parser.add_argument("--output", type=Path, default=Path("outputs/service-concurrency"))
    args = parser.parse_args(argv)
    photos: list[tuple[Path, dict | None]] = [(p, None) for p in args.photo]
    if args.small_dir:
        from semloc.map.api import camera_dict
        from semloc.synth import demo_dataset

        ds = demo_dataset("small", args.small_dir)
        photos += [(Path(ds.image_dir) / q.name, camera_dict(q.camera)) for q in ds.queries[: args.small_queries]]
    if not photos:
        parser.error("give --photo or --small-dir")
    jobs = [photos[i % len(photos)] for i in range(args.requests)]
    levels = [int(x) for x in args.concurrency.split(",")]
    first: dict[Path, dict] = {}
    rows = []
    for n in levels:
        with Service(args.map, n, args.requests, args.src, args.output) as svc:
            svc.localize(*photos[0])  # warm-up
            serial = {p: svc.localize(p, intr)[0] for p, intr in photos}  # one photo at a time, alone
            first = first or serial
            records, lat, wall = run_level(svc, jobs, args.clients)
        same = all(rec == serial[photo] for rec, (photo, _) in zip(records, jobs))
        as_first = all(rec == first[photo] for rec, (photo, _) in zip(records, jobs))
        p50, p95 = np.percentile(lat, [50, 95])
        rows.append((n, len(jobs), wall, len(jobs) / wall, p50, p95, same, as_first))
    load = os.getloadavg()
    print(
        f"## Service concurrency ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()})"
    )
    print()
    print(
        f"map {args.map}, {len(photos)} photos, {args.clients} clients, {args.requests} requests; src {args.src}; "
        f"{os.cpu_count()} cores; load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )
    print()
    print("| --max-concurrent | requests | wall (s) | photos/s | p50 (s) | p95 (s) | = serial | = N=1 service |")
    print("|---:|---:|---:|---:|---:|---:|---|---|")
    for n, k, wall, thr, p50, p95, same, as_first in rows:
        yes = lambda b: "yes" if b else "NO"  # noqa: E731
        print(f"| {n} | {k} | {wall:.1f} | {thr:.3f} | {p50:.2f} | {p95:.2f} | {yes(same)} | {yes(as_first)} |")
    return 0 if all(r[6] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
