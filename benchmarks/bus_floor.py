"""The bus's floor: what one zenoh message costs between two clients through a router.

Two client processes ping-pong a 100-byte message through an embedded router, one at a
time (latency-bound, like a lockstep tick's critical path), with the callbacks the
runtime uses (``handlers.Callback(indirect=False)``: run on zenoh's thread, enqueue
only). Reported: the round trip, and the CPU each end spends per round trip (one send
and one receive), from the clients' own ``process_time``. ``python -m
viscover.benchmarks.bus_floor`` prints it; ``bench run`` prints it beside its table.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time

__all__ = ["measure", "main"]


def _client(role: str, endpoint: str, n: int) -> None:
    import zenoh

    from viscover.bus import client_config

    q: queue.SimpleQueue = queue.SimpleQueue()
    me, other = ("a", "b") if role == "ping" else ("b", "a")
    with zenoh.open(client_config([endpoint])) as s:
        sub = s.declare_subscriber(f"floor/{me}", zenoh.handlers.Callback(
            lambda smp: q.put(smp.payload.to_bytes()), indirect=False))
        pub = s.declare_publisher(f"floor/{other}", congestion_control=zenoh.CongestionControl.BLOCK,
                                  reliability=zenoh.Reliability.RELIABLE)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.001)
        payload = b"x" * 100
        if role == "ping":
            time.sleep(0.3)  # the pong side's publisher matches too
            for _ in range(50):  # warm up
                pub.put(payload)
                q.get(timeout=10)
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(n):
                pub.put(payload)
                q.get(timeout=10)
            c1, t1 = time.process_time(), time.perf_counter()
            pub.put(b"stop")
            print(json.dumps({"rtt_us": (t1 - t0) / n * 1e6, "cpu_us": (c1 - c0) / n * 1e6}))
        else:
            c0 = None
            k = 0
            while True:
                msg = q.get(timeout=30)
                if msg == b"stop":
                    break
                if k == 50:
                    c0 = time.process_time()
                k += 1
                pub.put(msg)
            print(json.dumps({"cpu_us": (time.process_time() - c0) / max(k - 50, 1) * 1e6}))
        sub.undeclare()


def measure(n: int = 2000) -> dict:
    """Round trip and CPU per round trip at each end (microseconds)."""
    from viscover.bus import open_router

    with open_router() as (endpoint, _session):
        cmd = [sys.executable, "-m", "viscover.benchmarks.bus_floor", "--client"]
        pong = subprocess.Popen([*cmd, "pong", endpoint, str(n)], stdout=subprocess.PIPE, text=True)
        ping = subprocess.Popen([*cmd, "ping", endpoint, str(n)], stdout=subprocess.PIPE, text=True)
        try:
            a = json.loads(ping.communicate(timeout=120)[0])
            b = json.loads(pong.communicate(timeout=30)[0])
        finally:
            for p in (ping, pong):
                if p.poll() is None:
                    p.kill()
    return {"rtt_us": a["rtt_us"], "cpu_us_per_roundtrip_ping": a["cpu_us"],
            "cpu_us_per_roundtrip_pong": b["cpu_us"], "roundtrips": n}


def describe(r: dict) -> str:
    return (f"bus floor (zenoh ping-pong, 2 clients through a router, {r['roundtrips']} round "
            f"trips): {r['rtt_us']:.0f} us round trip; CPU per round trip (one send, one "
            f"receive) {r['cpu_us_per_roundtrip_ping']:.0f} us at one end, "
            f"{r['cpu_us_per_roundtrip_pong']:.0f} us at the other")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--client"]:
        _client(argv[1], argv[2], int(argv[3]))
        return 0
    print(describe(measure()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
