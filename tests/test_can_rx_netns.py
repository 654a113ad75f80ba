"""The fast udp_multicast drain on real sockets, in a private network namespace: the frames it returns
are exactly python-can's (ids, data, dlc, extended / remote / error / FD flags, order), the datagrams
python-can refuses are counted as errors one for one, and the drain routes, filters, drops its own
echoes and records what it hands on (drivers/can_rx.py)."""

from __future__ import annotations

import json
import textwrap

import pytest

from tests.netns_env import run_in_multicast_netns

_SCRIPT = textwrap.dedent("""
    import json, socket, time
    import can, msgpack
    from drivers.can_bus import open_bus
    from drivers.can_rx import (DrainStats, RxDrain, RxFrame, UdpMulticastReader, fast_reader,
                                message_tuple)
    from drivers.tap import RecordingBus

    GROUP, PORT = "239.74.163.11", 43130
    uri = f"udp_multicast:{GROUP}:{PORT}"
    tx, ref, fast, routed = open_bus(uri), open_bus(uri), open_bus(uri), open_bus(uri)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    msgs = [
        can.Message(arbitration_id=0x021, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\\x01\\x02"),
        can.Message(arbitration_id=0x029, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x040, is_extended_id=False, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(64))),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x02E, is_extended_id=False, data=bytes(8)),     # "own" id below
        can.Message(arbitration_id=0x061, is_extended_id=False, data=b"\\xff" * 8),  # claimed by sink 1
    ]
    garbage = [b"not a python-can frame", msgpack.packb({"hello": 1}),
               msgpack.packb({"arbitration_id": 5, "is_extended_id": False, "dlc": 3, "data": b"x"},
                             use_bin_type=True)]
    order = []
    for i, m in enumerate(msgs):
        tx.send(m)
        order.append(("frame", i))
        if i < len(garbage):
            raw.sendto(garbage[i], (GROUP, PORT))
            order.append(("garbage", i))
    time.sleep(0.2)

    ref_frames, ref_errors = [], 0
    while True:
        try:
            m = ref.recv(timeout=0)
        except can.CanError:
            ref_errors += 1
            continue
        if m is None:
            break
        ref_frames.append(message_tuple(m))

    # the reader alone, no filter: exactly python-can's frames
    reader = fast_reader(fast)
    assert isinstance(reader, UdpMulticastReader), reader
    frames = [RxFrame() for _ in range(64)]
    stats = DrainStats()
    errs = []
    n = reader.read(frames, 64, stats, lambda what, exc: errs.append(type(exc).__name__))
    fast_frames = [frames[k].as_tuple() for k in range(n)]

    # the drain: two sinks, routes by id, the firmware's own id 0x02E, a recording tap in front
    class Sink:
        def __init__(self):
            self.got = []
            self.errors = 0
        def take_frame(self, f, now_ns):
            self.got.append(f.as_tuple())
        def note_receive_error(self, what, exc):
            self.errors += 1
    class Rec:
        def __init__(self):
            self.frames = []
        def can_frame(self, t_ns, bus, ident, data, is_rx):
            self.frames.append((t_ns, bus, ident, bytes(data), is_rx))
    rec = Rec()
    tapped = RecordingBus(routed, "can0", lambda: 777, rec)
    a, b = Sink(), Sink()
    drain = RxDrain("can0", fast_reader(tapped), [a, b], [[0x021, 0x029, 0x02E], [0x061]], (lambda: 777, rec),
                    own_ids=[0x02E])
    got = drain.drain(5)

    def j(t):
        return [x.hex() if isinstance(x, bytes) else x for x in t]
    print(json.dumps({"ref": [j(t) for t in ref_frames], "ref_errors": ref_errors,
                      "fast": [j(t) for t in fast_frames], "fast_errors": stats.errors, "errs": errs,
                      "a": [j(t) for t in a.got], "b": [j(t) for t in b.got], "sink_errors": a.errors,
                      "drained": got, "filtered": drain.stats.filtered, "drain_errors": drain.stats.errors,
                      "recorded": [[t, bus, ident, data.hex(), rx]
                                   for t, bus, ident, data, rx in rec.frames]}))
    for bus in (tx, ref, fast, routed):
        bus.shutdown()
""")


@pytest.fixture(scope="module")
def result() -> dict[str, object]:
    proc = run_in_multicast_netns(_SCRIPT, timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    out: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def test_reader_returns_exactly_python_cans_frames_in_order(result: dict[str, object]) -> None:
    ref = result["ref"]
    assert isinstance(ref, list) and len(ref) == 8          # every frame sent, nothing else
    assert result["fast"] == ref
    flags = {(t[1], t[2], t[3], t[4]) for t in ref}          # extended, remote, error, fd all present
    assert {(True, False, False, False), (False, True, False, False), (False, False, True, False),
            (False, False, False, True)} <= flags


def test_refused_datagrams_are_counted_one_for_one(result: dict[str, object]) -> None:
    assert result["ref_errors"] == 3
    assert result["fast_errors"] == 3 and result["errs"] == ["ProtocolError"] * 3


def test_drain_routes_filters_drops_own_ids_and_records(result: dict[str, object]) -> None:
    ref = result["ref"]
    assert isinstance(ref, list)
    by_id = {t[0]: t for t in ref}
    err = [t for t in ref if t[3]]
    # sink 0 claims 0x021 and 0x029 (0x02E is the firmware's own: dropped); sink 1 claims 0x061;
    # the error frame goes to both; the extended, the FD 0x123 and 0x7FF frames are no one's
    assert result["a"] == [by_id[0x021], by_id[0x029], *err]
    assert result["b"] == [*err, by_id[0x061]]
    # filtered: the 4 frames that are no one's, and the invalid map for id 5 (not ours: dropped before
    # it is examined); the two datagrams that are no frame at all are errors, reported to the first
    # driver (its receive_errors)
    assert result["drained"] == 4 and result["filtered"] == 5 and result["drain_errors"] == 2
    assert result["sink_errors"] == 2
    # the recorder gets what was handed on, in order, stamped once per drain with the tap's clock,
    # the error frame with CAN_ERR_FLAG
    rec = result["recorded"]
    assert isinstance(rec, list)
    assert [(r[2], r[3]) for r in rec] == [(0x021, by_id[0x021][8]), (0x029, ""),
                                           (0x20000040, by_id[0x040][8]), (0x061, by_id[0x061][8])]
    assert all(r[0] == 777 and r[1] == "can0" and r[4] is True for r in rec)
