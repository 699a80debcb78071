"""Single-photo localization latency: one `semloc localize` process per photo vs the warm service.

    python benchmarks/latency.py                          # Lund door map + the small benchmark map
    python benchmarks/latency.py --skip-small             # Lund door only
    python benchmarks/latency.py --cli-runs 5 --service-runs 20 --threads 2

For each map it measures
- **CLI per photo**: wall time of `semloc localize --map MAP PHOTO --output F` in a fresh process
  (interpreter start, imports, map and model loading, one localization);
- **service, warm**: wall time of `POST /localize` (client side, over loopback HTTP) against a
  `semloc serve` that already answered one warm-up request; its start-up time (process start until
  `/health` answers) is reported separately;
- **peak memory** of the service process: VmHWM (peak RSS) from /proc at the end of the run.

Maps: the Lund door photos (tests/data/lund_door) without the held-out photo DSC_0006.JPG, which is
the query; the `small` rendered benchmark (generated under OUTPUT/benchmark-small unless
`--small-dir` points at one; generation takes long on 2 cores) built from its references with the
synth-small preset, queried with its first `--small-queries` query images (intrinsics given, the
renders carry no EXIF). Maps are built once under OUTPUT and reused. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT / "tests" / "data" / "lund_door"
LUND_QUERY = "DSC_0006.JPG"

logger = logging.getLogger("latency")


@dataclass
class Case:
    """One map and the photos to localize against it (with intrinsics JSON where there is no EXIF)."""

    label: str
    map_dir: Path
    photos: list[Path]
    intrinsics: list[dict | None] = field(default_factory=list)


@dataclass
class Row:
    label: str
    mode: str
    seconds: list[float]
    note: str = ""

    def cells(self) -> list[str]:
        s = np.asarray(self.seconds)
        p50, p95 = np.percentile(s, [50, 95]) if len(s) else (float("nan"), float("nan"))
        return [self.label, self.mode, str(len(s)), f"{p50:.2f}", f"{p95:.2f}", self.note]


def _env(threads: int, src: Path = ROOT / "src") -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(src)}
    return env


def lund_case(out: Path, prebuilt: Path | None = None) -> Case:
    from semloc.datasets.colmap import load_colmap
    from semloc.map import build_map

    map_dir = prebuilt or out / "map-lund-door"
    if not (map_dir / "manifest.json").exists():
        ds = load_colmap(LUND / "images", LUND / "colmap")
        refs = [r for r in ds.references if r.name != LUND_QUERY]
        t0 = time.perf_counter()
        build_map(LUND / "images", replace(ds, references=refs), map_dir, overwrite=True)
        logger.info("Lund door map built in %.1f s", time.perf_counter() - t0)
    manifest = json.loads((map_dir / "manifest.json").read_text())
    label = f"Lund door ({manifest['num_images']} refs, {manifest['features']['max_keypoints']} kp)"
    return Case(label, map_dir, [LUND / "images" / LUND_QUERY], [None])


def small_case(out: Path, small_dir: Path | None, num_queries: int, prebuilt: Path | None = None) -> Case:
    from semloc.map import build_map
    from semloc.map.api import camera_dict
    from semloc.synth import demo_dataset

    dataset = demo_dataset("small", small_dir or out / "benchmark-small")
    map_dir = prebuilt or out / "map-small"
    if not (map_dir / "manifest.json").exists():
        t0 = time.perf_counter()
        build_map(dataset.image_dir, replace(dataset, queries=[]), map_dir, preset="synth-small", overwrite=True)
        logger.info("small map built in %.1f s", time.perf_counter() - t0)
    queries = dataset.queries[:num_queries]
    return Case(
        f"small ({len(dataset.references)} refs)",
        map_dir,
        [Path(dataset.image_dir) / q.name for q in queries],
        [camera_dict(q.camera) for q in queries],
    )


def cli_per_photo(case: Case, runs: int, threads: int, work: Path, src: Path = ROOT / "src") -> Row:
    seconds = []
    inner = []
    for i in range(runs):
        photo = case.photos[i % len(case.photos)]
        intr = case.intrinsics[i % len(case.photos)]
        out = work / f"cli-{i}.jsonl"
        cmd = [sys.executable, "-m", "semloc.cli", "-q", "localize", "--map", str(case.map_dir), str(photo)]
        cmd += ["--output", str(out)]
        if intr is not None:
            cmd += ["--intrinsics", json.dumps(intr)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=_env(threads, src), capture_output=True, text=True)
        seconds.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            raise SystemExit(f"semloc localize failed ({proc.returncode}): {proc.stderr[-2000:]}")
        rec = json.loads(out.read_text().splitlines()[0])
        inner.append(float(rec["timings"].get("total", float("nan"))))
    return Row(
        case.label, "CLI, one process per photo", seconds, f"of which localization {np.median(inner):.2f} s (median)"
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def service_warm(case: Case, runs: int, threads: int, work: Path, src: Path = ROOT / "src") -> tuple[Row, float, float]:
    """(row of warm request times, start-up seconds, peak RSS MiB)."""
    import httpx

    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "semloc.cli", "-q", "serve", "--map", str(case.map_dir), "--port", str(port)]
    cmd += ["--threads", str(threads), "--queue", "0", "--temp-dir", str(work / "service-temp")]
    log = open(work / "service.log", "wb")  # noqa: SIM115 - closed below
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=_env(threads, src), stdout=log, stderr=subprocess.STDOUT)
    try:
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"semloc serve exited with {proc.returncode}: see {work / 'service.log'}")
            try:
                if httpx.get(base + "/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        startup = time.perf_counter() - t0

        def post(i: int) -> float:
            photo = case.photos[i % len(case.photos)]
            intr = case.intrinsics[i % len(case.photos)]
            data = {"intrinsics": json.dumps(intr)} if intr is not None else {}
            t = time.perf_counter()
            res = httpx.post(
                base + "/localize", files={"image": (photo.name, photo.read_bytes())}, data=data, timeout=600
            )
            dt = time.perf_counter() - t
            if res.status_code != 200:
                raise SystemExit(f"POST /localize: {res.status_code} {res.text}")
            return dt

        post(0)  # warm-up (first-call allocations), not counted
        seconds = [post(i) for i in range(runs)]
        rss = _peak_rss_mib(proc.pid)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
        log.close()
    return Row(case.label, "service, warm (POST /localize)", seconds), startup, rss


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, default=Path("outputs/latency"))
    parser.add_argument("--skip-small", action="store_true", help="only the Lund door map")
    parser.add_argument("--lund-map", type=Path, help="an existing Lund door map without DSC_0006.JPG (else built)")
    parser.add_argument("--small-dir", type=Path, help="an already generated small benchmark")
    parser.add_argument(
        "--small-map", type=Path, help="an existing map of the small benchmark's references (else built)"
    )
    parser.add_argument("--small-queries", type=int, default=5)
    parser.add_argument("--cli-runs", type=int, default=5)
    parser.add_argument("--service-runs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (CLI and service alike)")
    parser.add_argument(
        "--baseline-src",
        type=Path,
        help="also measure this source tree (e.g. a git worktree of an earlier commit), in the same run",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
    args.output.mkdir(parents=True, exist_ok=True)

    cases = [lund_case(args.output, args.lund_map)]
    if not args.skip_small:
        cases.append(small_case(args.output, args.small_dir, args.small_queries, args.small_map))
    rows: list[Row] = []
    extra: list[str] = []
    sources = [("", ROOT / "src")]
    if args.baseline_src:
        sources.insert(0, (f" [{args.baseline_src.parent.name}/{args.baseline_src.name}]", args.baseline_src))
    for case in cases:
        for tag, src in sources:
            work = args.output / ("work-" + case.map_dir.name + tag.strip(" []").replace("/", "-"))
            work.mkdir(parents=True, exist_ok=True)
            row = cli_per_photo(case, args.cli_runs, args.threads, work, src)
            row.label += tag
            rows.append(row)
            row, startup, rss = service_warm(case, args.service_runs, args.threads, work, src)
            row.label += tag
            row.note = f"start-up {startup:.1f} s; peak RSS {rss:.0f} MiB"
            rows.append(row)
            extra.append(f"- {case.label}{tag}: service peak memory (VmHWM) {rss:.0f} MiB, start-up {startup:.1f} s")

    load = os.getloadavg()
    print(f"## Localization latency ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})")
    print()
    print(
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch threads {args.threads}; "
        f"load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1/5/15 min)"
    )
    print()
    print("| map | mode | n | p50 (s) | p95 (s) | notes |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r.cells()) + " |")
    print()
    print("\n".join(extra))
    return 0


if __name__ == "__main__":
    sys.exit(main())
