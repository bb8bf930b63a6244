"""Load test of the render service on loopback: one client, then many, bounded in time and count.

Starts ``isomarch-server serve`` on a free 127.0.0.1 port (or uses --url), renders small frames
with one client and then with ``--clients`` concurrent clients, and prints frames/s of both,
latency percentiles, every status code seen, and the server's RSS over the run. It passes
(exit 0) when every response is a 200 with an EXR file or a documented 503 with Retry-After,
and the RSS at the end is within ``--rss-slack-mb`` of the RSS after the warm-up.

A client that gets a 503 waits before retrying: the Retry-After seconds by default, as a client
should, or with ``--backoff SECONDS`` a short jittered pause, the way impatient clients hammer
(more 503s, more client CPU, and on this 2-core machine fewer frames).

    .venv/bin/python bench/load_test.py                 # 1 client 15 s, then 32 clients 60 s
    .venv/bin/python bench/load_test.py --clients 8 --duration 10 --single-duration 5
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

EXR_MAGIC = b"\x76\x2f\x31\x01"
MAX_REQUESTS = 1_000_000  # a hard bound on any phase, whatever the duration


def scene(width: int, height: int) -> dict:
    return {
        "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
        "field": {"falloff": "soft", "threshold": 0.3,
                  "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2}},
        "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40,
                   "width": width, "height": height},
        "render": {"grid": {"resolution": 32}},
    }


@dataclass
class Phase:
    name: str
    clients: int
    statuses: collections.Counter = field(default_factory=collections.Counter)
    latencies: list[float] = field(default_factory=list)
    bad: list[str] = field(default_factory=list)
    seconds: float = 0.0
    server_cpu_s: float = float("nan")
    client_cpu_s: float = float("nan")

    @property
    def frames(self) -> int:
        return self.statuses.get(200, 0)

    def pct(self, q: float) -> float:
        if not self.latencies:
            return float("nan")
        xs = sorted(self.latencies)
        return xs[min(len(xs) - 1, int(q * len(xs)))]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (threads included)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, queue_size: int) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("isomarch-server")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env["ISOMARCH_QUEUE_SIZE"] = str(queue_size)
    return subprocess.Popen(
        [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def wait_healthy(url: str, proc: subprocess.Popen | None, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc is not None and proc.poll() is not None:
            raise SystemExit(f"the server exited with {proc.returncode} during start-up")
        try:
            if httpx.get(f"{url}/v1/health", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit("the server did not become healthy")


async def client_loop(c: httpx.AsyncClient, body: bytes, phase: Phase, stop_at: float,
                      backoff: str, counter: list[int]) -> None:
    headers = {"content-type": "application/json"}
    while time.monotonic() < stop_at and counter[0] < MAX_REQUESTS:
        counter[0] += 1
        t = time.perf_counter()
        try:
            r = await c.post("/v1/render", content=body, headers=headers)
        except httpx.HTTPError as exc:
            phase.statuses[f"error:{type(exc).__name__}"] += 1
            phase.bad.append(repr(exc))
            await asyncio.sleep(0.1)
            continue
        dt = time.perf_counter() - t
        phase.statuses[r.status_code] += 1
        if r.status_code == 200:
            phase.latencies.append(dt)
            if not r.content.startswith(EXR_MAGIC) or int(r.headers["content-length"]) != len(
                r.content
            ):
                phase.bad.append("200 without a well-formed EXR body")
        elif r.status_code == 503:
            ok = r.headers.get("retry-after", "").isdigit() and r.json().get("code") == (
                "queue_full"
            )
            if not ok:
                phase.bad.append(f"503 without Retry-After/queue_full: {r.text[:200]}")
            if backoff == "retry-after":
                await asyncio.sleep(int(r.headers.get("retry-after", "1")))
            else:
                await asyncio.sleep(random.uniform(0.5, 1.5) * float(backoff))
        else:
            phase.bad.append(f"unexpected {r.status_code}: {r.text[:200]}")


async def run_phase(url: str, phase: Phase, duration: float, body: bytes, backoff: str,
                    token: str | None, pid: int | None) -> None:
    cpu0 = cpu_s(pid) if pid else float("nan")
    me0 = time.process_time()
    limits = httpx.Limits(max_connections=phase.clients, max_keepalive_connections=phase.clients)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    counter = [0]
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=120,
                                 headers=headers) as c:
        t0 = time.monotonic()
        stop_at = t0 + duration
        await asyncio.gather(*(client_loop(c, body, phase, stop_at, backoff, counter)
                               for _ in range(phase.clients)))
        phase.seconds = time.monotonic() - t0
    phase.server_cpu_s = (cpu_s(pid) if pid else float("nan")) - cpu0
    phase.client_cpu_s = time.process_time() - me0


def report(p: Phase) -> str:
    fps = p.frames / p.seconds if p.seconds else 0.0
    codes = ", ".join(f"{k}: {v}" for k, v in sorted(p.statuses.items(), key=str))
    per_frame = 1e3 * p.server_cpu_s / p.frames if p.frames else float("nan")
    ncpu = os.cpu_count() or 1
    return (f"{p.name:>12}  {p.clients:3d} client(s)  {p.seconds:6.1f} s  "
            f"{p.frames:7d} frames  {fps:8.1f} frames/s  "
            f"p50 {1e3 * p.pct(0.5):7.1f} ms  p95 {1e3 * p.pct(0.95):7.1f} ms  [{codes}]\n"
            f"{'':>14}CPU: server {p.server_cpu_s:6.1f} s ({per_frame:.1f} ms/frame), "
            f"load client {p.client_cpu_s:6.1f} s, of {ncpu * p.seconds:.0f} core-s "
            f"({ncpu} cores)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of the many-client run")
    ap.add_argument("--single-duration", type=float, default=15.0,
                    help="seconds of the one-client run")
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--height", type=int, default=24)
    ap.add_argument("--queue-size", type=int, default=8, help="ISOMARCH_QUEUE_SIZE of the server")
    ap.add_argument("--backoff", default="retry-after",
                    help="after a 503: 'retry-after', or a pause in seconds (jittered)")
    ap.add_argument("--url", help="use a running server (loopback only) instead of starting one")
    ap.add_argument("--token", default=os.environ.get("ISOMARCH_TOKEN"))
    ap.add_argument("--rss-slack-mb", type=float, default=64.0)
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    args = ap.parse_args()

    proc = None
    if args.url:
        host = httpx.URL(args.url).host
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise SystemExit("--url must be a loopback address")
        url = args.url.rstrip("/")
    else:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        proc = start_server(port, args.queue_size)
    try:
        wait_healthy(url, proc)
        body = json.dumps(scene(args.width, args.height)).encode()
        # warm-up: compile and first-launch the kernels of this scene
        for _ in range(3):
            httpx.post(f"{url}/v1/render", content=body, timeout=120,
                       headers={"content-type": "application/json",
                                **({"Authorization": f"Bearer {args.token}"}
                                   if args.token else {})})
        pid = proc.pid if proc else None
        print(f"machine load average before the run: {os.getloadavg()[0]:.2f}")
        rss: list[tuple[float, float]] = []

        async def sample_rss(stop: asyncio.Event) -> None:
            while pid is not None and not stop.is_set():
                rss.append((time.monotonic(), rss_mb(pid)))
                try:
                    await asyncio.wait_for(stop.wait(), timeout=1.0)
                except TimeoutError:
                    pass

        single = Phase("single", 1)
        many = Phase("concurrent", args.clients)

        async def run_all() -> None:
            stop = asyncio.Event()
            sampler = asyncio.create_task(sample_rss(stop))
            await run_phase(url, single, args.single_duration, body, args.backoff, args.token,
                            pid)
            await run_phase(url, many, args.duration, body, args.backoff, args.token, pid)
            stop.set()
            await sampler

        asyncio.run(run_all())
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()

    print(f"frames {args.width}x{args.height}, server queue_size {args.queue_size}, "
          f"backoff after 503: {args.backoff}")
    print(report(single))
    print(report(many))
    ok = not single.bad and not many.bad
    for p in (single, many):
        for msg in collections.Counter(p.bad).most_common(5):
            print(f"  BAD ({p.name}): {msg[1]} x {msg[0]}")
    figures = {
        p.name: {"clients": p.clients, "seconds": p.seconds,
                 "frames_per_s": p.frames / p.seconds if p.seconds else 0.0,
                 "p50_ms": 1e3 * p.pct(0.5), "p95_ms": 1e3 * p.pct(0.95),
                 "server_cpu_s": p.server_cpu_s, "client_cpu_s": p.client_cpu_s,
                 "statuses": {str(k): v for k, v in p.statuses.items()}}
        for p in (single, many)
    }
    if rss:
        start, end = rss[0][1], rss[-1][1]
        peak = max(v for _, v in rss)
        flat = end - start <= args.rss_slack_mb
        ok = ok and flat
        print(f"server RSS: start {start:.1f} MB, end {end:.1f} MB, peak {peak:.1f} MB, "
              f"{len(rss)} samples -> {'flat' if flat else 'GROWING'} "
              f"(slack {args.rss_slack_mb:g} MB)")
        figures["rss_mb"] = {"start": start, "end": end, "peak": peak}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
