"""Motor protocols as registered objects (drivers.protocols.PROTOCOLS, hil.robot.peers.PEERS).

Each finding of the review gets a test that failed before the registry: protocol names compared
as strings all over the tree, a failed MIT send labelled with a CANSimple node (id >> 5), the
MIT driver writing ODrive axis states into the neutral feedback, and a log without a channel
column mapped by ``id >> 5`` (every AK steering motor of ak-steering.toml landed on can0).
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import can
import pytest

from drivers import cansimple as cs
from drivers import mit
from drivers.busload import can_loads
from drivers.logreader import CanFrame, FlightLog, map_channels
from drivers.mit import MIT, MitDriver
from drivers.motor_protocol import MotorProtocol
from drivers.odrive import CANSIMPLE
from drivers.protocols import PROTOCOLS, frame_nodes, protocol
from drivers.tap import failed_send_payload
from firmware_py.config import PROTOCOLS as CONFIG_CHOICES
from firmware_py.config import load_config
from firmware_py.errors import ConfigError
from firmware_py.replay import FrameDecoder, error_frame_event
from hil.robot.mit_sim import SimMit
from hil.robot.peers import PEERS

REPO = Path(__file__).resolve().parent.parent
AK = REPO / "config" / "examples" / "ak-steering.toml"
NAMES = {"mit", "odrive", "cansimple"}
# the registry and each protocol's own modules may name protocols; nothing else may compare them
ALLOWED = {"drivers/protocols.py", "drivers/mit.py", "drivers/odrive.py", "drivers/cansimple.py",
           "drivers/motor_protocol.py", "hil/robot/peers.py", "firmware_py/config.py"}
_ch = itertools.count()


def _string_comparisons(path: Path) -> list[int]:
    """Lines where a protocol name is compared (==, !=, in) as a string literal."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.Compare):
            continue
        for side in (node.left, *node.comparators):
            elts = side.elts if isinstance(side, ast.Tuple | ast.List | ast.Set) else [side]
            if any(isinstance(e, ast.Constant) and isinstance(e.value, str) and e.value.lower() in NAMES
                   for e in elts):
                lines.append(node.lineno)
    return lines


def test_no_protocol_name_is_compared_outside_the_registry() -> None:
    found = {}
    for pkg in ("firmware_py", "drivers", "hil"):
        for p in sorted((REPO / pkg).rglob("*.py")):
            rel = p.relative_to(REPO).as_posix()
            if rel not in ALLOWED and (lines := _string_comparisons(p)):
                found[rel] = lines
    assert found == {}


def test_the_comparison_finder_sees_a_planted_comparison(tmp_path: Path) -> None:
    p = tmp_path / "x.py"
    p.write_text('def f(m):\n    return m.protocol == "mit" or m.protocol in ("odrive",)\n', encoding="utf-8")
    assert _string_comparisons(p) == [2, 2]


def test_every_registered_protocol_has_a_peer_and_is_a_config_choice() -> None:
    assert set(PROTOCOLS) == set(PEERS) == set(CONFIG_CHOICES) == {"odrive", "mit"}
    assert all(isinstance(p, MotorProtocol) and PROTOCOLS[name] is p for name, p in PROTOCOLS.items())
    with pytest.raises(ConfigError, match=r"unknown motor protocol 'canopen' \(registered: odrive, mit\)"):
        protocol("canopen")


def test_bus_load_entries_come_from_each_protocol() -> None:
    """DLCs from the frame tables, not restated: CANSimple's layouts, MIT's 8-byte command/reply."""
    cfg = load_config(AK)
    streams = {(s.motor, s.message): s.dlc for bl in can_loads(cfg) for s in bl.streams}
    assert streams[("hub1", "Set_Input_Torque")] == cs.LAYOUTS[cs.Cmd.SET_INPUT_TORQUE].dlc
    assert streams[("hub1", "Heartbeat")] == cs.LAYOUTS[cs.Cmd.HEARTBEAT].dlc
    rng = mit.MitRanges()
    assert streams[("steer3", "MIT command")] == len(mit.encode_command(rng, 0, 0, 0, 0, 0))
    assert streams[("steer3", "MIT reply")] == len(mit.encode_reply(6, rng, 0, 0, 0))


def test_failed_mit_send_is_labelled_with_the_ak_motor_not_a_cansimple_node() -> None:
    """Old: node = id >> 5 = 0 for MIT id 6 (hub1's ODrive node), no motor."""
    cfg = load_config(AK)
    steer3 = next(m for m in cfg.motors if m.name == "steer3")
    assert steer3.protocol == "mit" and steer3.bus == "can2"
    err = CanFrame(0, "can2", 0x001, failed_send_payload(steer3.node_id, b""), False, is_error=True)
    name, node, motor, sig, _ = error_frame_event(err, cfg.motors)
    assert (name, node, motor, sig["failed_send_id"]) == ("SEND_FAILED", steer3.node_id, "steer3", "0x006")
    assert FrameDecoder(motors=cfg.motors).decode(err)[1:3] == (steer3.node_id, "steer3")
    # an ODrive send on can0 is its node (0x2E = node 1, hub2)
    od = CanFrame(0, "can0", 0x001, failed_send_payload(0x2E, b""), False, is_error=True)
    assert error_frame_event(od, cfg.motors)[1:3] == (1, "hub2")
    # no configured motor sends that id: no guess
    stray = CanFrame(0, "can2", 0x001, failed_send_payload(0x3F0, b""), False, is_error=True)
    assert error_frame_event(stray, cfg.motors)[1:3] == (None, "")


def test_mit_driver_leaves_odrive_axis_states_out_of_the_feedback() -> None:
    """Old: axis_state = 1 at start and 8 (ODrive CLOSED_LOOP_CONTROL) on the first reply."""
    cfg = load_config(AK)
    motors = [m for m in cfg.motors if m.bus == "can2"]
    ch = f"test_registry_{next(_ch)}"
    a, b = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    try:
        d = MitDriver(a, motors, cfg.can)
        sim = SimMit(b, [m.node_id for m in motors])
        d.start(0)
        for t in range(1, 6):
            d.poll(t * 1_000_000)
            sim.process(t * 1_000_000)
        d.poll(7_000_000)
        assert d.ready and all(sim.motor_mode)
        assert [fb.axis_state for fb in d.feedback] == [0, 0]
        d.safe_stop()
        assert [fb.axis_state for fb in d.feedback] == [0, 0]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_log_without_channels_maps_mit_frames_to_their_motors_bus() -> None:
    """A python-can CSV of ak-steering: MIT commands to ids 4..7 and replies on the master id.
    Old: id >> 5 = 0 for all of them, i.e. hub1's node: every frame was put on can0."""
    cfg = load_config(AK)
    rng = mit.MitRanges()
    frames = []
    for m in cfg.motors:
        if m.protocol == "mit":
            cmd, reply = mit.encode_command(rng, 0, 0, 0, 0, 1.0), mit.encode_reply(m.node_id, rng, 0, 0, 0)
            frames.append(CanFrame(0, "", m.node_id, cmd, False))
            frames.append(CanFrame(0, "", mit.DEFAULT_MASTER_ID, reply, True))
        else:
            torque = cs.encode_input_torque(1.0)
            frames.append(CanFrame(0, "", cs.torque_command_id(m.node_id), torque, False))
    log = FlightLog(Path("x.csv"), frames=frames, can_file="x.csv")
    map_channels(log, [(b.name, b.uri) for b in cfg.can.buses], cfg.motors)
    want = []
    for m in cfg.motors:
        want += [m.bus, m.bus] if m.protocol == "mit" else [m.bus]
    assert [f.bus for f in log.frames] == want
    assert {f.bus for f in log.frames} == {"can0", "can1", "can2"}


def test_frame_owner_per_protocol() -> None:
    cfg = load_config(AK)
    rng = mit.MitRanges()
    reply6 = mit.encode_reply(6, rng, 0, 0, 0)
    assert [m.name for m in frame_nodes(cfg.motors, 0, reply6, True)] == ["steer3"]
    assert [m.name for m in frame_nodes(cfg.motors, 0x2E, b"", False)] == ["hub2"]
    assert MIT.frame_node(0, b"", True) is None           # a reply without its byte 0 names no motor
    assert CANSIMPLE.frame_node(0x800, b"", True) is None  # not an 11-bit id
