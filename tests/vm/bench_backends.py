"""Benchmark (not a test): python-can send and receive cost per frame, socketcan vs
udp_multicast vs virtual, measured in one process on one machine, printed as µs and ratios.

Runs where ``make vcan-test`` runs its tests (the VM, or a host with vcan0). udp_multicast is
measured only when every network interface here is ``lo`` or a CAN device (inside the VM:
no network card), after ``ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo``;
its frames stay on lo (TTL 1).

Method: per backend, a sender bus and a receiver bus; ``BATCH`` frames sent back to back
(send cost = elapsed / BATCH); after a pause the receiver drains what arrived with
``recv(timeout=0)`` (receive cost = elapsed / frames received; a batch fits in the socket
buffers, ``lost`` counts any frame that did not arrive). ``ROUNDS`` batches,
median per-frame cost reported.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import can

BATCH = 200
ROUNDS = 6
SETTLE_S = 0.2
CAN_ARPHRD = 280


def _only_lo_and_can() -> bool:
    for name in os.listdir("/sys/class/net"):
        if name == "lo":
            continue
        if Path(f"/sys/class/net/{name}/type").read_text().strip() != str(CAN_ARPHRD):
            return False
    return True


def _buses(backend: str) -> tuple[can.BusABC, can.BusABC]:
    if backend == "socketcan":
        return (can.Bus(interface="socketcan", channel="vcan0"),
                can.Bus(interface="socketcan", channel="vcan0"))
    if backend == "udp_multicast":
        kw = {"interface": "udp_multicast", "channel": "239.74.163.9", "port": 43199, "hop_limit": 1}
        return can.Bus(**kw), can.Bus(**kw)
    return (can.Bus(interface="virtual", channel="bench", receive_own_messages=False),
            can.Bus(interface="virtual", channel="bench", receive_own_messages=False))


def measure(backend: str) -> tuple[float, float, int]:
    """(median send µs/frame, median receive µs/frame, frames lost)."""
    tx, rx = _buses(backend)
    msg = can.Message(arbitration_id=0x06C, is_extended_id=False, data=bytes(8))
    send_us: list[float] = []
    recv_us: list[float] = []
    lost = 0
    try:
        for _ in range(ROUNDS):
            t0 = time.perf_counter_ns()
            for _ in range(BATCH):
                tx.send(msg)
            t1 = time.perf_counter_ns()
            time.sleep(SETTLE_S)                       # everything delivered before the drain
            got = 0
            t2 = time.perf_counter_ns()
            while rx.recv(timeout=0) is not None:
                got += 1
            t3 = time.perf_counter_ns()
            lost += BATCH - got
            send_us.append((t1 - t0) / BATCH / 1e3)
            recv_us.append((t3 - t2) / max(got, 1) / 1e3)
    finally:
        tx.shutdown()
        rx.shutdown()
    return statistics.median(send_us), statistics.median(recv_us), lost


def main() -> int:
    backends = ["socketcan", "virtual"]
    if _only_lo_and_can():
        subprocess.run(["ip", "link", "set", "lo", "multicast", "on"], check=False)
        subprocess.run(["ip", "route", "replace", "224.0.0.0/4", "dev", "lo"], check=False)
        backends.insert(1, "udp_multicast")
    else:
        print("bench: udp_multicast skipped (this machine has network interfaces other than lo/CAN)")
    res = {b: measure(b) for b in backends}
    print(f"bench: python-can {can.__version__}, {BATCH} frames x {ROUNDS} rounds, median per frame")
    for b, (s, r, lost) in res.items():
        print(f"bench: {b:14s} send {s:7.2f} µs  recv {r:7.2f} µs  lost {lost}")
    sc_s, sc_r, _ = res["socketcan"]
    for b in backends[1:]:
        s, r, _ = res[b]
        print(f"bench: socketcan / {b}: send {sc_s / s:.2f}x  recv {sc_r / r:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
