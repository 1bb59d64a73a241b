"""robot.py -- the SO-101 (SO-ARM101) arm of the thesis (§7 setup, §9 EMA / IK consistency), in the order data
flows: Feetech STS3215 protocol -> bus over pyserial -> LeRobot-compatible calibration -> the arm -> URDF kinematics
and IK -> the EMA-filtered controller; then an emulated servo bus on a simulated clock (tests, sim.py) and the CLI.

Run it:
    python robot.py demo --emulated                 # controller over the emulated bus, ~1 s (= bare `python robot.py`)
    python robot.py fk 0 -1.2 1.2 0.6 0             # pose of gripper_frame_link in base_link
    python robot.py ik 0.25 0 0.05 --rot6d -1 0 0 1 0 0   # joints for a pose, jaw pointing down (rot6d optional)
    python robot.py ping --port /dev/ttyACM0        # real arm: ping ids 1..6 (model 777, firmware, voltage)
    python robot.py read --port /dev/ttyACM0 --calibration cal.json   # present joints (raw, deg, rad)
    python robot.py calibrate --port /dev/ttyACM0 --calibration cal.json   # interactive, LeRobot procedure
    python robot.py torque-off --port /dev/ttyACM0  # (--port emulated: the same on the emulated servos)

Dimensions and units (metres and radians; degrees only at the LeRobot calibration boundary):
    q      (5,)  arm joints, URDF rad, order JOINT_NAMES; zero = middle of each calibrated range
    T      (4,4) homogeneous pose of gripper_frame_link in base_link
    rot6d  (6,)  first two columns of R row by row [r00, r01, r10, r11, r20, r21] (docs/conventions.md "Actions")
    ee6d   (10,) [x, y, z, rot6d, gripper] per arm, gripper 1 = closed; (20,) = two arms, the first is driven
    raw    (6,)  servo steps (4096 per turn) after the homing offset (Present_Position), order MOTOR_NAMES;
                 gripper opening 0 = closed .. 1 = open
    J      (6,5) IK Jacobian: position rows, then rot_weight x orientation rows (m/rad)
    N            a batch (joint vectors, poses)

On a real arm: a dry run (SO101(..., dry_run=True)) sends no write at all; torque goes on with the held goals
inside the calibrated range and every goal written is clamped into it; a non-finite or malformed action is refused
before anything is sent; disconnect switches torque off on every servo even if interrupted once.

Sources: "facts Sn.n" is a section of docs/facts.md (part S). The URDF is assets/so101/so101_new_calib_nomesh.urdf
(TheRobotStudio SO-ARM100 @ fda892c, meshes removed); "memory table" is Feetech's STS3215 memory table V3.6
(tests/fixtures/so101/sts3215_memory_table_feetech_v3.6.csv); "protocol manual" is Feetech's Serial Bus Smart
Control Servo Communication Protocol Manual V1.01; "LeRobot <file>" is a file of LeRobot 0.6.1 (PyPI lerobot/).
Departures from the thesis (LeRobot + placo): our own Levenberg-Marquardt IK iterated to convergence instead of
placo's single QP step per call (facts S5.1); the EMA constant is not given in the thesis (ours: alpha = 0.5).
"""
import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import asdict, astuple, dataclass, fields

import numpy as np

# === 0. The arm at a glance: URDF joints (facts S3.1) and motor ids (LeRobot robots/so_follower) ======================

# so101_new_calib_nomesh.urdf exactly as written (3.14159, 1.5708 literally): (name, origin xyz, origin rpy, limits),
# each about its own z: base_link -> shoulder_link -> upper_arm_link -> lower_arm_link -> wrist_link -> gripper_link.
_URDF_JOINTS = [
    ("shoulder_pan", (0.0388353, -8.97657e-09, 0.0624), (3.14159, 4.18253e-17, -3.14159), (-1.91986, 1.91986)),
    ("shoulder_lift", (-0.0303992, -0.0182778, -0.0542), (-1.5708, -1.5708, 0.0), (-1.74533, 1.74533)),
    ("elbow_flex", (-0.11257, -0.028, 1.73763e-16), (-3.63608e-16, 8.74301e-16, 1.5708), (-1.69, 1.69)),
    ("wrist_flex", (-0.1349, 0.0052, 3.62355e-17), (4.02456e-15, 8.67362e-16, -1.5708), (-1.65806, 1.65806)),
    ("wrist_roll", (5.55112e-17, -0.0611, 0.0181), (1.5708, 0.0486795, 3.14159), (-2.74385, 2.84121)),
]
_URDF_EE = ((-0.0079, -0.000218121, -0.0981274), (0.0, 3.14159, 0.0))   # gripper_link -> gripper_frame_link
GRIPPER_LIMITS_RAD = (-0.174533, 1.74533)                        # jaw joint "gripper": closed at the lower limit
JOINT_NAMES = [j[0] for j in _URDF_JOINTS]                       # the 5 arm joints, FK order
JOINT_LIMITS_RAD = np.array([j[3] for j in _URDF_JOINTS])       # (5, 2) [lower, upper]
# Ready pose (IK fallback seed, the emulator's power-on pose): jaw down and forward, EE ~0.21 m in front of the
# base and 0.11 m up, every joint well inside its limits (chosen with fk()).
REST_Q = np.array([0.0, -0.5, 0.5, 1.2, 0.0])
MOTOR_NAMES = JOINT_NAMES + ["gripper"]                          # ids 1..6 as LeRobot so_follower.py
MOTOR_IDS = {name: i + 1 for i, name in enumerate(MOTOR_NAMES)}

# === 1. Feetech STS3215 protocol (facts S1.1-S1.7): control table, sign-magnitude values, packets, status parser ======

# name -> (addr, bytes, sign_bit or None, access, min, max, power-on default). Addresses/sizes: LeRobot names
# (facts S1.7, LeRobot motors/feetech/tables.py); ranges/defaults: the memory table. Below 40: EEPROM.
CONTROL_TABLE = {
    "Firmware_Major_Version": (0, 1, None, "R", 0, 255, 3),
    "Firmware_Minor_Version": (1, 1, None, "R", 0, 255, 6),
    "Model_Number": (3, 2, None, "R", 0, 65535, 777),          # bytes 9, 3 (memory table rows 3/4)
    "ID": (5, 1, None, "RW", 0, 253, 1),
    "Baud_Rate": (6, 1, None, "RW", 0, 7, 0),                   # 0 = 1 Mbps
    "Return_Delay_Time": (7, 1, None, "RW", 0, 254, 0),         # 2 us per unit
    "Response_Status_Level": (8, 1, None, "RW", 0, 1, 1),       # 0: reply only to READ/PING
    "Min_Position_Limit": (9, 2, None, "RW", 0, 4094, 0),
    "Max_Position_Limit": (11, 2, None, "RW", 1, 4095, 4095),
    "Max_Temperature_Limit": (13, 1, None, "RW", 0, 100, 70),   # deg C
    "Max_Voltage_Limit": (14, 1, None, "RW", 0, 254, 80),       # 0.1 V
    "Min_Voltage_Limit": (15, 1, None, "RW", 0, 254, 40),
    "Max_Torque_Limit": (16, 2, None, "RW", 0, 1000, 1000),     # copied to Torque_Limit (48) at power-on
    "Phase": (18, 1, None, "RW", 0, 254, 12),                   # bit 4 = multi-turn feedback (LeRobot clears it)
    "Unloading_Condition": (19, 1, None, "RW", 0, 254, 44),
    "LED_Alarm_Condition": (20, 1, None, "RW", 0, 254, 47),
    "P_Coefficient": (21, 1, None, "RW", 0, 254, 32),
    "D_Coefficient": (22, 1, None, "RW", 0, 254, 32),
    "I_Coefficient": (23, 1, None, "RW", 0, 254, 0),
    "Minimum_Startup_Force": (24, 2, None, "RW", 0, 1000, 16),
    "CW_Dead_Zone": (26, 1, None, "RW", 0, 32, 1),
    "CCW_Dead_Zone": (27, 1, None, "RW", 0, 32, 1),
    "Protection_Current": (28, 2, None, "RW", 0, 511, 500),     # 6.5 mA per unit
    "Angular_Resolution": (30, 1, None, "RW", 1, 100, 1),
    "Homing_Offset": (31, 2, 11, "RW", -2047, 2047, 0),         # sign bit 11; Present = Actual - Offset
    "Operating_Mode": (33, 1, None, "RW", 0, 3, 0),             # 0 = position servo
    "Protective_Torque": (34, 1, None, "RW", 0, 254, 20),
    "Protection_Time": (35, 1, None, "RW", 0, 254, 200),
    "Overload_Torque": (36, 1, None, "RW", 0, 254, 80),
    "Velocity_closed_loop_P_proportional_coefficient": (37, 1, None, "RW", 0, 254, 10),
    "Over_Current_Protection_Time": (38, 1, None, "RW", 0, 254, 200),
    "Velocity_closed_loop_I_integral_coefficient": (39, 1, None, "RW", 0, 254, 10),
    "Torque_Enable": (40, 1, None, "RW", 0, 128, 0),            # 128 = "current position becomes 2048"
    "Acceleration": (41, 1, None, "RW", 0, 254, 0),             # 100 step/s^2 per unit, 0 = no ramp
    "Goal_Position": (42, 2, 15, "RW", -32766, 32766, 0),
    "Goal_Time": (44, 2, None, "RW", 0, 1000, 0),
    "Goal_Velocity": (46, 2, 15, "RW", -32766, 32766, 0),       # step/s, 0 = maximum speed
    "Torque_Limit": (48, 2, None, "RW", 0, 1000, 1000),
    "Lock": (55, 1, None, "RW", 0, 1, 0),
    "Present_Position": (56, 2, 15, "R", -32767, 32767, 0),
    "Present_Velocity": (58, 2, 15, "R", -32767, 32767, 0),
    "Present_Load": (60, 2, 10, "R", -1023, 1023, 0),
    "Present_Voltage": (62, 1, None, "R", 0, 255, 0),           # 0.1 V
    "Present_Temperature": (63, 1, None, "R", 0, 255, 0),
    "Status": (65, 1, None, "R", 0, 255, 0),                    # same bits as the status packet's ERR
    "Moving": (66, 1, None, "R", 0, 1, 0),
    "Present_Current": (69, 2, 15, "R", -32767, 32767, 0),      # 6.5 mA per unit
    "Maximum_Acceleration": (85, 1, None, "RW", 0, 254, 254),   # factory parameter; LeRobot writes 254
}
INST = dict(PING=0x01, READ=0x02, WRITE=0x03, REG_WRITE=0x04, ACTION=0x05, SYNC_READ=0x82, SYNC_WRITE=0x83)
CHANGES_A_SERVO = {0x03, 0x04, 0x05, 0x06, 0x83}                 # WRITE, REG_WRITE, ACTION, RESET, SYNC_WRITE
BROADCAST_ID = 0xFE
ERROR_BITS = {0x01: "input voltage error", 0x02: "angle sensor error", 0x04: "overheat", 0x08: "over-current",
              0x10: "angle error (bit 4)", 0x20: "overload"}     # facts S1.2 (SDK ERRBIT_*), memory table addr 65
MODEL_STS3215 = 777


def decode_error(err):
    """ERR byte -> list of error names (empty when 0)."""
    return [name for bit, name in ERROR_BITS.items() if err & bit] + (["unknown bits"] if err & 0xC0 else [])


def encode_value(reg, value):
    """Register value -> little-endian bytes, sign-magnitude where the register has a sign bit (facts S1.5; each
    signed range fits its magnitude bits)."""
    addr, n, sign, _, lo, hi, _ = CONTROL_TABLE[reg]
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"{reg}={v} is outside its range {lo}..{hi} (STS3215 memory table)")
    if sign is not None and v < 0:
        v = (1 << sign) | -v                                         # sign bit set, magnitude below it
    return v.to_bytes(n, "little")


def decode_value(reg, data):
    """Little-endian bytes -> int, sign-magnitude decoded (facts S1.5: m = r & (2^b - 1); negative if bit b)."""
    _, n, sign, _, _, _, _ = CONTROL_TABLE[reg]
    r = int.from_bytes(bytes(data[:n]), "little")
    if sign is None:
        return r
    m = r & ((1 << sign) - 1)
    return -m if (r >> sign) & 1 else m


def checksum(body):
    """~(ID + LEN + INST/ERR + params) & 0xFF over the bytes after FF FF (facts S1.1)."""
    return (~sum(body)) & 0xFF


def instruction_packet(servo_id, inst, params=b""):
    """FF FF ID LEN INST P1..PN CHK with LEN = N + 2 (facts S1.1)."""
    if not 0 <= servo_id <= 0xFE:
        raise ValueError(f"servo id {servo_id} is outside 0..254")
    if len(params) + 6 > 250:
        raise ValueError(f"packet of {len(params) + 6} bytes exceeds the 250-byte limit (facts S1.1)")
    body = bytes([servo_id, len(params) + 2, inst]) + bytes(params)
    return b"\xff\xff" + body + bytes([checksum(body)])


# The instructions this driver sends (facts S1.3); SYNC_* and ACTION go to the broadcast id.
def ping_packet(servo_id): return instruction_packet(servo_id, INST["PING"])
def read_packet(servo_id, addr, n): return instruction_packet(servo_id, INST["READ"], bytes([addr, n]))
def write_packet(servo_id, addr, data): return instruction_packet(servo_id, INST["WRITE"], bytes([addr]) + bytes(data))
def sync_read_packet(addr, n, ids): return instruction_packet(BROADCAST_ID, INST["SYNC_READ"], bytes([addr, n, *ids]))
def action_packet(): return instruction_packet(BROADCAST_ID, INST["ACTION"])


def sync_write_packet(addr, n, data_by_id):
    """n bytes at addr on every listed servo in one packet: LEN = (n+1)*k + 4 (facts S1.3; protocol manual §1.4.5)."""
    assert all(len(d) == n for d in data_by_id.values()), f"sync_write data must be {n} bytes per id"
    return instruction_packet(BROADCAST_ID, INST["SYNC_WRITE"], bytes([addr, n]) + b"".join(
        bytes([i]) + bytes(d) for i, d in data_by_id.items()))


def scan_status(buf):
    """Parse a byte stream of status packets FF FF ID LEN ERR P.. CHK (facts S1.2, SDK rxPacket rules): garbage
    before FF FF is skipped; ID > 0xFD, LEN > 250 or < 2, ERR > 0x7F -> drop one byte and resync. Returns a list of
    (kind, id, err, params), kind 'ok', 'checksum' (bad checksum) or 'truncated' (the stream ends inside the last)."""
    out, i, n = [], 0, len(buf)
    while i + 1 < n:
        if buf[i] != 0xFF or buf[i + 1] != 0xFF:
            i += 1
            continue
        if i + 5 > n:                                               # header seen, not even ID LEN ERR yet
            out.append(("truncated", buf[i + 2] if i + 2 < n else None, None, b""))
            break
        sid, ln, err = buf[i + 2], buf[i + 3], buf[i + 4]
        if sid > 0xFD or ln > 250 or ln < 2 or err > 0x7F:
            i += 1
            continue
        end = i + 4 + ln                                            # index one past CHK
        if end > n:
            out.append(("truncated", sid, err, b""))
            break
        if checksum(buf[i + 2:end - 1]) != buf[end - 1]:
            out.append(("checksum", sid, err, b""))
            i += 1                                                  # the "packet" may be garbage: resync
            continue
        out.append(("ok", sid, err, bytes(buf[i + 5:end - 1])))
        i = end
    return out


# === 2. FeetechBus: one request/response at a time over a pyserial(-like) port (facts S1.6, S6.2, S7.1) ===============

class BusError(RuntimeError):
    """Communication failure (timeout, corrupt or truncated reply, serial port error). .failures = {id: reason},
    .values = what did arrive."""

    def __init__(self, msg, failures=None, values=None):
        super().__init__(msg)
        self.failures, self.values = failures or {}, values or {}


class ServoError(BusError):
    """A servo answered, but its status byte reports a fault (overload, input voltage, ...)."""


class FeetechBus:
    """Feetech STS bus on `port`: a device path (opened with pyserial at 1,000,000 baud 8N1) or any object with
    write(bytes) -> int, read(n) -> bytes (fewer on timeout) and reset_input_buffer(); its now(), if it has one
    (the emulator's simulated clock), times the deadlines. read_only=True refuses every instruction that changes a
    servo (a dry run). An adapter that echoes what it sends is detected: an echo is never taken for a reply.
    FTDI adapters (/dev/ttyUSB*) on Linux: set /sys/bus/usb-serial/devices/ttyUSBx/latency_timer to 1, else every
    reply waits for the 16 ms default latency timer (facts S7.1); Waveshare boards are /dev/ttyACM*."""

    def __init__(self, port, baudrate=1_000_000, timeout_ms=50.0, retries=2, read_only=False):
        if isinstance(port, str):
            import serial  # pyserial, imported here so the emulator works without it
            try:
                port = serial.Serial(port, baudrate, bytesize=8, parity="N", stopbits=1, timeout=0.001)
            except serial.SerialException as e:
                raise BusError(f"cannot open serial port {port!r} ({e}); check the USB cable and the device "
                               f"name (ls /dev/ttyACM* /dev/ttyUSB*)") from e
        for m in ("write", "read", "reset_input_buffer"):
            if not callable(getattr(port, m, None)):
                raise TypeError(f"port object {port!r} has no {m}(); pass a device path or a pyserial-like object")
        self.port, self.retries, self.read_only = port, retries, read_only
        self.byte_s = 10.0 / baudrate                                # 8N1 = 10 bits per byte (facts S1.6)
        self.timeout_s = timeout_ms / 1000.0                         # LeRobot / Feetech SDK LATENCY_TIMER = 50 ms
        self.now = getattr(port, "now", time.monotonic)
        self.lock = threading.RLock()
        self.echo = None                                             # does the adapter echo? None = not known yet
        self.response_level = {}                                     # id -> Response_Status_Level (default 1)
        self.errors = {}                                             # id -> its last status byte (0 = no fault)
        self.stats = dict(packets=0, missing=0, corrupt=0, retries=0)  # missing = timeout or garbled

    # ---- one transaction --------------------------------------------------------------------------
    def _port(self, method, *args):
        try:
            return getattr(self.port, method)(*args)
        except OSError as e:                                         # serial.SerialException is an OSError
            raise BusError(f"serial port error ({e}); check the USB cable") from e

    def _send(self, packet):
        """Drop stale input (it would look like replies), then send one packet."""
        if self.read_only and packet[4] in CHANGES_A_SERVO:
            raise BusError(f"read-only bus (dry run): refusing instruction 0x{packet[4]:02X} to id {packet[2]}")
        self._port("reset_input_buffer")
        self._port("write", packet)
        self.stats["packets"] += 1

    @staticmethod
    def _parse(buf, reply_ids, n_data):
        """-> ({id: (err, params)}, {id: 'corrupt' | 'truncated'}) for the ids asked, each parsed on its own (the
        Feetech SDK way, facts S1.6); other ids and garbage are discarded."""
        got, bad = {}, {}
        for kind, sid, err, params in scan_status(buf):
            if sid in reply_ids and kind == "ok" and len(params) == n_data:
                got.setdefault(sid, (err, params))
            elif sid in reply_ids:                                   # bad checksum, wrong LEN or cut short
                bad[sid] = "truncated" if kind == "truncated" else "corrupt"
        return got, bad

    def _collect(self, packet, reply_ids, n_data):
        """Read until a status packet per id arrived or the deadline passed -> (bytes, got, bad). A leading copy
        of `packet` is skipped unless the adapter is known not to echo."""
        expect = (6 + n_data) * len(reply_ids) + (len(packet) if self.echo else 0)
        deadline = self.now() + self.byte_s * (expect + 3) + self.timeout_s  # facts S1.6 LeRobot formula
        buf, got, bad = bytearray(), {}, {}
        while len(got) < len(reply_ids) and self.now() <= deadline:
            chunk = self._port("read", max(expect - len(buf), int(getattr(self.port, "in_waiting", 0) or 0), 1))
            if chunk:
                buf += chunk
                skip = len(packet) if self.echo is not False and buf.startswith(packet) else 0
                got, bad = self._parse(buf[skip:], reply_ids, n_data)
        return buf, got, bad

    def _transact(self, packet, reply_ids, n_data):
        """Send one packet and collect the replies -> ({id: (err, params)}, {id: reason})."""
        with self.lock:
            self._send(packet)
            if not reply_ids:
                return {}, {}
            buf, got, bad = self._collect(packet, reply_ids, n_data)
            if self.echo is None and buf:                            # the first bytes back: learn about the echo
                self.echo = buf.startswith(packet)
                if bytes(buf) == packet:
                    # only a copy came back: an echo, or a reply equal to the request byte for byte (a ping
                    # answered with ERR 0x01). A 1-byte READ of ID tells: its echo has LEN 4, a reply LEN 3.
                    probe = read_packet(reply_ids[0], CONTROL_TABLE["ID"][0], 1)
                    self._send(probe)
                    self.echo = self._collect(probe, reply_ids[:1], 1)[0].startswith(probe)
                    if not self.echo:
                        got, bad = self._parse(buf, reply_ids, n_data)
        fails = {sid: (f"{bad[sid]} status packet" if sid in bad else "no status packet (timeout)" if not buf else
                       "only the adapter's echo of the request came back" if bytes(buf) == packet else
                       "no valid status packet (garbled or missing)") for sid in reply_ids if sid not in got}
        for sid in fails:
            self.stats["corrupt" if sid in bad else "missing"] += 1
        self.errors.update({sid: err for sid, (err, _) in got.items()})
        return got, fails

    def _unicast(self, sid, packet, n_data, what, retries=None):
        tries = 1 + (self.retries if retries is None else retries)
        for k in range(tries):
            got, fails = self._transact(packet, [sid], n_data)
            if sid in got:
                return got[sid]
            self.stats["retries"] += k + 1 < tries
        raise BusError(f"servo {sid}: {what}: {fails[sid]} after {tries} tries; check its cable, power and id",
                       failures=fails)

    # ---- public API -------------------------------------------------------------------------------
    def ping(self, sid, retries=None):
        """PING one id; returns its status byte (raises BusError when it does not answer)."""
        return self._unicast(sid, ping_packet(sid), 0, "ping", retries)[0]

    def read(self, sid, reg, retries=None):
        """READ one register (by CONTROL_TABLE name) -> decoded int."""
        addr, n = CONTROL_TABLE[reg][:2]
        return decode_value(reg, self._unicast(sid, read_packet(sid, addr, n), n, f"read {reg}", retries)[1])

    def write(self, sid, reg, value, retries=None):
        """WRITE one register; waits for the status packet when the servo's Response_Status_Level is 1."""
        addr, n, _, access = CONTROL_TABLE[reg][:4]
        if access != "RW":
            raise ValueError(f"{reg} is read-only (STS3215 memory table)")
        pkt = write_packet(sid, addr, encode_value(reg, value))
        if sid == BROADCAST_ID or self.response_level.get(sid, 1) == 0:
            self._transact(pkt, [], 0)                               # no status packet comes back
            return 0
        return self._unicast(sid, pkt, 0, f"write {reg}={value}", retries)[0]

    def sync_read(self, reg, ids, retries=None):
        """SYNC_READ one register from several ids -> {id: value}. Only the ids that failed are asked again; raises
        BusError (with .values for the ids that did answer) if any still fail."""
        addr, n = CONTROL_TABLE[reg][:2]
        values, pending, fails = {}, list(ids), {}
        for k in range(1 + (self.retries if retries is None else retries)):
            self.stats["retries"] += k > 0
            got, fails = self._transact(sync_read_packet(addr, n, pending), pending, n)
            values.update({sid: decode_value(reg, data) for sid, (err, data) in got.items()})
            pending = [i for i in pending if i not in got]
            if not pending:
                return values
        detail = "; ".join(f"id {i}: {fails[i]}" for i in pending)
        raise BusError(f"sync_read {reg} failed for ids {pending} ({detail})", failures=fails, values=values)

    def sync_write(self, reg, values):
        """SYNC_WRITE one register on several ids ({id: value}); broadcast, no reply (facts S1.3)."""
        addr, n = CONTROL_TABLE[reg][:2]
        self._transact(sync_write_packet(addr, n, {i: encode_value(reg, v) for i, v in values.items()}), [], 0)


# === 3. Calibration: LeRobot's JSON file, raw steps <-> degrees / radians (facts S2.3-S2.5, S6.1) =====================

STEPS = 4096                                                     # resolution, 0.087890625 deg/step (facts S1.7)
LEROBOT_DIVISOR = 4095                                           # LeRobot divides by resolution - 1 (facts S2.5)


@dataclass
class MotorCalibration:
    """One motor of a LeRobot calibration JSON (facts S2.4): raw steps in the offset-corrected frame."""
    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int


class CalibrationError(ValueError):
    pass


def _range_deg(lo, hi):
    """Symmetric calibrated range (steps) around 2047 that stays inside +-limit (degrees) of the URDF."""
    k = int(math.floor(min(-lo, hi) * LEROBOT_DIVISOR / 360.0))
    return 2047 - k, 2047 + k


# The emulator's and the tests' calibration: homing offsets of the real LeRobot file in facts S2.4, ranges inside
# the URDF limits; wrist_roll 0..4095 as LeRobot forces it; gripper 1400..2650 (~110 deg, the URDF jaw -10..100 deg).
DEFAULT_CALIBRATION = {
    name: MotorCalibration(MOTOR_IDS[name], 0, off, *rng) for name, off, rng in zip(
        MOTOR_NAMES, (-2005, -2018, -898, -1176, -221, 1324),
        [_range_deg(*np.degrees(JOINT_LIMITS_RAD[j])) for j in range(4)] + [(0, 4095), (1400, 2650)])}


def check_calibration(cal):
    """Validate a {name: MotorCalibration} dict; raises CalibrationError naming the bad value."""
    if set(cal) != set(MOTOR_NAMES):
        raise CalibrationError(f"calibration motors {sorted(cal)} must be exactly {MOTOR_NAMES}")
    for name, c in cal.items():
        for f, v in asdict(c).items():                              # JSON integers only: no null, NaN, 1.5, "12"
            if type(v) is not int:
                raise CalibrationError(f"calibration {name}.{f} = {v!r} ({type(v).__name__}); expected an integer "
                                       f"(LeRobot calibration format): fix the file or recalibrate")
        for bad, what in ((c.id != MOTOR_IDS[name], f".id = {c.id}, the SO-101 uses id {MOTOR_IDS[name]}"),
                          (abs(c.homing_offset) > 2047, f".homing_offset = {c.homing_offset} is outside -2047..2047"),
                          (not 0 <= c.range_min < c.range_max <= 4095, f" range {c.range_min}..{c.range_max} must "
                           f"satisfy 0 <= range_min < range_max <= 4095; recalibrate the joint"),
                          (c.drive_mode not in (0, 1), f".drive_mode = {c.drive_mode}, expected 0 or 1")):
            if bad:
                raise CalibrationError(f"calibration {name}{what}")
    return cal


def load_calibration(path):
    """Read a LeRobot calibration JSON ({name: {id, drive_mode, homing_offset, range_min, range_max}})."""
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError) as e:                              # also bad UTF-8 / JSON
        raise CalibrationError(f"cannot read calibration file {path!r}: {e}") from e
    need = sorted(f.name for f in fields(MotorCalibration))
    for name, v in (d.items() if isinstance(d, dict) else [("the top level", d)]):
        if not isinstance(v, dict) or sorted(v) != need:
            raise CalibrationError(f"{path}: {name} is {json.dumps(v)[:60]}, expected an object with fields {need} "
                                   f"(LeRobot calibration format)")
    try:
        return check_calibration({name: MotorCalibration(**v) for name, v in d.items()})
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None


def save_calibration(cal, path):
    """Write LeRobot's format (draccus dump, indent 4, motor order as given) atomically."""
    from machinery.files import write_atomic  # the project's one file writer (torch-free)
    check_calibration(cal)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps({name: asdict(c) for name, c in cal.items()}, indent=4))


# ---- normalisation (facts S2.5, LeRobot motors/motors_bus.py _normalize/_unnormalize) -----------------
# c: one MotorCalibration, or stack_calibration()'s (6,) arrays -- then every motor converts at once.
def raw_to_deg(raw, c):
    """DEGREES mode: (raw - mid) * 360 / 4095. LeRobot quirk: the divisor is resolution - 1 = 4095, so one step
    is 0.087912 deg instead of 0.087890625 deg; kept so joint values match LeRobot-recorded datasets."""
    return (np.asarray(raw, dtype=np.float64) - (c.range_min + c.range_max) / 2.0) * 360.0 / LEROBOT_DIVISOR


def deg_to_raw(deg, c):
    """Inverse of raw_to_deg with LeRobot's int() truncation (not rounding)."""
    return np.trunc(np.asarray(deg, dtype=np.float64) * LEROBOT_DIVISOR / 360.0
                    + (c.range_min + c.range_max) / 2.0).astype(np.int64)


def raw_to_range100(raw, c):
    """RANGE_0_100 (gripper): 0 = fully closed (range_min), 100 = fully open; clamped; drive_mode inverts."""
    v = (np.clip(raw, c.range_min, c.range_max) - c.range_min) / (c.range_max - c.range_min) * 100.0
    return np.where(c.drive_mode, 100.0 - v, v)


def range100_to_raw(v, c):
    v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 100.0)
    v = np.where(c.drive_mode, 100.0 - v, v)
    return np.trunc(v / 100.0 * (c.range_max - c.range_min) + c.range_min).astype(np.int64)


def gripper_open_to_rad(open_frac):
    """Gripper opening fraction (LeRobot 0..100 / 100) -> URDF jaw angle, assuming the calibrated range spans the
    URDF jaw limits linearly (our assumption; the URDF jaw joint does not move gripper_frame_link)."""
    lo, hi = GRIPPER_LIMITS_RAD
    return lo + np.clip(open_frac, 0.0, 1.0) * (hi - lo)


def stack_calibration(cal):
    """{name: MotorCalibration} -> one MotorCalibration of (6,) arrays in MOTOR_NAMES order (or cal, if stacked)."""
    if isinstance(cal, MotorCalibration):
        return cal
    return MotorCalibration(*np.array([astuple(cal[n]) for n in MOTOR_NAMES]).T)   # (6, 5) -> five (6,) columns


def raw_to_joints(raw, cal):
    """raw (6,) Present_Position -> (q (5,) URDF rad, gripper opening in [0, 1]). q = deg2rad(LeRobot degrees)
    per joint, no sign or offset (facts S3.3, LeRobot model/kinematics.py)."""
    c = stack_calibration(cal)
    return np.radians(raw_to_deg(raw, c)[:5]), float(raw_to_range100(raw, c)[5]) / 100.0


def joints_to_raw(q, gripper_open, cal):
    """(q (5,) rad, gripper opening 0..1) -> raw goals (6,), each clamped to its calibrated range."""
    c = stack_calibration(cal)
    raw = deg_to_raw(np.degrees(np.append(q, 0.0)), c)              # (6,): the five joints, then ...
    raw[5] = range100_to_raw(100.0 * gripper_open, c)[5]            # ... the gripper in RANGE_0_100
    return np.clip(raw, c.range_min, c.range_max)


def calibrated_limits_rad(cal):
    """(5, 2) joint limits in rad: the calibrated range intersected with the URDF limits."""
    c = stack_calibration(cal)
    lim = np.radians(np.stack([raw_to_deg(c.range_min, c), raw_to_deg(c.range_max, c)], 1)[:5])
    return np.stack([np.maximum(lim[:, 0], JOINT_LIMITS_RAD[:, 0]), np.minimum(lim[:, 1], JOINT_LIMITS_RAD[:, 1])], 1)


def half_turn_homing(raw_mid):
    """Homing offset that makes the middle pose read 2047 (LeRobot _get_half_turn_homings: raw - 2047), wrapped
    modulo 4096 into -2047..2047 so a joint parked near the 0/4095 seam cannot overflow (facts S6.1, LeRobot #1296)."""
    h = (int(raw_mid) - 2047 + 2048) % STEPS - 2048                 # -2048..2047
    return 2047 if h == -2048 else h                                 # -2048 is not representable: 1 step off


def sweep_range(samples, homing_offset):
    """Range of motion from a sweep of Present_Position readings, unwrapping crossings of the 0/4095 seam
    (LeRobot's plain min/max returns (~0, ~4095) then, facts S6.1). If the unwrapped travel leaves 0..4095 the
    homing offset is shifted so the travel is centred on 2047. Returns (homing_offset, range_min, range_max)."""
    s = np.asarray(samples, dtype=np.int64)
    if s.size < 2:
        raise CalibrationError("range sweep recorded fewer than 2 readings; move the joint through its range")
    u = s[0] + np.concatenate([[0], np.cumsum((np.diff(s) + STEPS // 2) % STEPS - STEPS // 2)])  # unwrapped
    lo, hi = int(u.min()), int(u.max())
    if hi - lo >= STEPS - 1:
        raise CalibrationError(f"joint travelled {hi - lo} steps (a full turn or more); it must stay in one turn")
    if lo < 0 or hi > STEPS - 1:
        shift = (lo + hi) // 2 - 2047                                # Present = Actual - Offset: offset += shift
        homing_offset = half_turn_homing(homing_offset + shift + 2047)
        lo, hi = lo - shift, hi - shift
    return homing_offset, lo, hi


# === 4. The arm: connect, configure, calibrate, torque, goals (facts S2.2-S2.6, S6.2) =================================

class SafetyStop(RuntimeError):
    """The arm was stopped or an action refused (repeated bus failures, voltage or overload fault, bad action)."""


# LeRobot's SO-101 configuration (facts S2.2, LeRobot so_follower.configure), then the gripper's protection
# (LeRobot PR #1809: a jaw squeezing an object must not burn out; Max_Torque_Limit loads into 48 only at power-on).
CONFIGURATION = dict(Return_Delay_Time=0, Maximum_Acceleration=254, Acceleration=254, Operating_Mode=0,
                     P_Coefficient=16, I_Coefficient=0, D_Coefficient=32)
GRIPPER_CONFIGURATION = dict(Max_Torque_Limit=500, Torque_Limit=500, Protection_Current=250, Overload_Torque=25)


class SO101:
    """The six-motor SO-101 follower on a FeetechBus. Use as a context manager: torque is switched off on exit,
    on Ctrl-C and on an unhandled error (LeRobot disable_torque_on_disconnect).
    dry_run=True opens the bus read-only: nothing that changes a servo is ever sent (no EEPROM write, no goal, no
    torque change); connect() returns what a real run would write, write_goal_raw() only clamps."""

    def __init__(self, bus, calibration=None, dry_run=False):
        self.bus = bus if isinstance(bus, FeetechBus) else FeetechBus(bus)
        self.dry_run = self.bus.read_only = bool(dry_run) or self.bus.read_only
        self.ids = [MOTOR_IDS[n] for n in MOTOR_NAMES]
        self.use_calibration(calibration)

    def use_calibration(self, cal):
        """.cal = {name: MotorCalibration} (LeRobot's file, validated) or None; .cal6 = the same stacked (6,)."""
        self.cal = None if cal is None else check_calibration(cal)
        self.cal6 = None if cal is None else stack_calibration(cal)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.disconnect()

    # ---- connect ------------------------------------------------------------------------------------
    def handshake(self):
        """Ping ids 1..6, require model 777 and one firmware version (LeRobot _assert_motors_exist / _same_firmware),
        read Response_Status_Level. Returns {name: dict(model, firmware, voltage_V, status)}."""
        info, read = {}, self.bus.read
        for name, sid in MOTOR_IDS.items():
            self.bus.ping(sid)
            model = read(sid, "Model_Number")
            if model != MODEL_STS3215:
                raise BusError(f"servo {sid} ({name}) reports model {model}, expected STS3215 ({MODEL_STS3215})")
            fw = (read(sid, "Firmware_Major_Version"), read(sid, "Firmware_Minor_Version"))
            self.bus.response_level[sid] = read(sid, "Response_Status_Level")
            info[name] = dict(id=sid, model=model, firmware=fw, voltage_V=read(sid, "Present_Voltage") / 10,
                              status=decode_error(read(sid, "Status")))
        if len({v["firmware"] for v in info.values()}) > 1:
            raise BusError(f"servos run different firmware versions {sorted({v['firmware'] for v in info.values()})}; "
                           f"update them to one version (Feetech FD software), as LeRobot requires")
        return info

    def planned_writes(self, configure=True):
        """Read and compare -> [(id, motor, register, present, wanted)]: the calibration (EEPROM: Homing_Offset,
        Min/Max_Position_Limit) where the servos disagree with it, then LeRobot's configuration where it differs
        (Phase: clear the multi-turn bit 4, LeRobot PR #3373)."""
        out = []
        for name, sid in MOTOR_IDS.items():
            c = self.cal[name]
            want = dict(Homing_Offset=c.homing_offset, Min_Position_Limit=c.range_min, Max_Position_Limit=c.range_max)
            if configure:
                want.update(CONFIGURATION, Phase=None, **(GRIPPER_CONFIGURATION if name == "gripper" else {}))
            for reg, v in want.items():
                now = self.bus.read(sid, reg)
                v = now & ~0x10 if reg == "Phase" else v
                if now != v:
                    out.append((sid, name, reg, now, v))
        return out

    def connect(self, configure=True, enable_torque=True):
        """Handshake; write the calibration where the servos disagree with it and LeRobot's configuration (torque
        off first: EEPROM takes writes only then); voltage and health checks; torque on (facts S2.2). Returns
        planned_writes(): what was written -- in a dry run what a real run would write, and nothing is sent."""
        if self.cal is None:
            raise CalibrationError("no calibration loaded: run `python robot.py calibrate --port PORT "
                                   "--calibration FILE` or pass a LeRobot calibration JSON")
        self.handshake()
        writes = self.planned_writes(configure)
        if writes and not self.dry_run:
            self.torque(False)
            for sid, _, reg, _, v in writes:
                self.bus.write(sid, reg, v)
        if enable_torque:
            self.check_health()
            if not self.dry_run:
                self.torque(True)
        return writes

    def check_health(self):
        """Before torque goes on: SafetyStop when a servo's input voltage is outside its Min/Max_Voltage_Limit
        (facts S6.2), then ServoError when its Status register (65) reports another fault: overload, overheat,
        over-current, angle sensor."""
        for name, sid in MOTOR_IDS.items():
            v, lo, hi = (self.bus.read(sid, r) for r in ("Present_Voltage", "Min_Voltage_Limit", "Max_Voltage_Limit"))
            if not lo <= v <= hi:
                raise SafetyStop(f"servo {sid} ({name}) input {v / 10:.1f} V is outside its {lo / 10:.1f}-"
                                 f"{hi / 10:.1f} V limits; use the supply matching the servos (7.4 V servos: 5 V PSU)")
        for i, t in self.bus.sync_read("Present_Temperature", self.ids, retries=2).items():
            if t >= 52:                                              # LeRobot monitor warning threshold (facts S6.2)
                print(f"warning: servo {i} is at {t} deg C (>= 52); let the arm cool down", file=sys.stderr)
        bad = {i: decode_error(v & ~0x01) for i, v in self.bus.sync_read("Status", self.ids, retries=2).items()
               if v & ~0x01}
        if bad:
            raise ServoError("; ".join(f"servo {i} ({MOTOR_NAMES[i - 1]}) reports {', '.join(e)}" for i, e in
                                       bad.items()) + ": remove the load / let it cool, power-cycle the arm (an "
                             "overloaded STS3215 stops answering until then, facts S6.2)", failures=bad)

    def is_calibrated(self):
        """Servo registers 31/9/11 equal the calibration (LeRobot is_calibrated)."""
        return not self.planned_writes(configure=False)

    def torque(self, on):
        """Torque on/off for all six. Before switching on, Goal_Position := Present_Position clamped into the
        calibrated range: nothing jumps (a goal left from before a homing-offset change would be driven to at full
        speed), and a joint resting outside its range is held just inside it, not beyond."""
        if on:
            raw = self.read_raw(retries=5)
            if self.cal is not None:
                raw = np.clip(raw, self.cal6.range_min, self.cal6.range_max)
            self.bus.sync_write("Goal_Position", dict(zip(self.ids, raw.tolist())))
        for sid in self.ids:
            self.bus.write(sid, "Torque_Enable", int(on))
            self.bus.write(sid, "Lock", int(on))                     # LeRobot: Lock 1 with torque on, 0 with it off

    def disconnect(self):
        """Torque off on every servo (a dry run sends nothing). A Ctrl-C or a bus / USB error on one servo does not
        skip the others: each failed servo is tried again after the rest; then a Ctrl-C is re-raised, and so is
        the first error if a servo still could not be switched off (a warning names it)."""
        if self.dry_run:
            return
        pending, interrupt, error = list(self.ids), None, None
        for _ in range(2):
            for sid in list(pending):
                try:
                    self.bus.write(sid, "Torque_Enable", 0, retries=5)
                    self.bus.write(sid, "Lock", 0, retries=5)
                    pending.remove(sid)
                except KeyboardInterrupt as e:                       # finish the job first, then stop
                    interrupt = interrupt or e
                except BusError as e:                                # a USB error is one too (FeetechBus._port)
                    error = error or e
        if pending:
            print(f"warning: torque may still be on for servo(s) {pending} ({error}); switch the arm's power off",
                  file=sys.stderr)
        if interrupt is not None or pending:
            raise interrupt or error

    # ---- runtime --------------------------------------------------------------------------------------
    def read_raw(self, retries=None):
        """Present_Position of ids 1..6 (one SYNC_READ) -> (6,) int."""
        vals = self.bus.sync_read("Present_Position", self.ids, retries)
        return np.array([vals[i] for i in self.ids])

    def read_joints(self, retries=None):
        """(q (5,) URDF rad, gripper opening 0..1 (1 = open))."""
        return raw_to_joints(self.read_raw(retries), self.cal6)

    def write_goal_raw(self, raw):
        """One SYNC_WRITE of Goal_Position, each clamped to its calibrated range (a dry run only clamps) -> (6,)."""
        raw = np.clip(np.asarray(raw, dtype=np.int64), self.cal6.range_min, self.cal6.range_max)
        if not self.dry_run:
            self.bus.sync_write("Goal_Position", dict(zip(self.ids, raw.tolist())))
        return raw

    def faults(self):
        """{name: [error names]} of the servos whose latest status byte on the bus reports a fault."""
        return {n: decode_error(self.bus.errors[i]) for n, i in MOTOR_IDS.items() if self.bus.errors.get(i)}

    def calibrate(self, input_fn=input, sweep_done=None, period_s=0.02, print_fn=print):
        """Interactive LeRobot calibration (facts S2.3) with the seam handled: middle pose -> homing offsets, then a
        range sweep (all joints but wrist_roll, which gets 0..4095). sweep_done() -> True ends the sweep (default:
        ENTER pressed). Stores and returns the new calibration (save it with save_calibration)."""
        self.torque(False)
        for sid in self.ids:
            self.bus.write(sid, "Operating_Mode", 0)
        input_fn("Move every joint of the arm to the middle of its range, then press ENTER...")
        for sid in self.ids:                                         # reset: raw readings = actual positions
            for reg, v in (("Homing_Offset", 0), ("Min_Position_Limit", 0), ("Max_Position_Limit", 4095)):
                self.bus.write(sid, reg, v)
        homing = [half_turn_homing(r) for r in self.read_raw(retries=5)]
        for sid, h in zip(self.ids, homing):
            self.bus.write(sid, "Homing_Offset", h)
        if sweep_done is None:
            ev = threading.Event()
            threading.Thread(target=lambda: (input_fn("Move each joint (except wrist_roll) through its whole range, "
                                                      "then press ENTER..."), ev.set()), daemon=True).start()
            sweep_done = ev.is_set
        samples = [self.read_raw(retries=5)]
        while not sweep_done():
            if not hasattr(self.bus.port, "now"):                    # a real port: LeRobot samples every 20 ms
                time.sleep(period_s)
            samples.append(self.read_raw(retries=5))
        samples, cal = np.array(samples), {}                         # (S, 6)
        for j, (name, sid) in enumerate(MOTOR_IDS.items()):
            h, lo, hi = (homing[j], 0, 4095) if name == "wrist_roll" else sweep_range(samples[:, j], homing[j])
            if hi - lo < 20:
                raise CalibrationError(f"{name} moved only {hi - lo} steps during the sweep; move it through "
                                       f"its full range and calibrate again")
            cal[name] = MotorCalibration(sid, 0, int(h), int(lo), int(hi))
        self.use_calibration(cal)
        for sid, _, reg, _, v in self.planned_writes(configure=False):   # into EEPROM (torque is off)
            self.bus.write(sid, reg, v)
        print_fn("calibration: " + ", ".join(f"{n} off={c.homing_offset} {c.range_min}..{c.range_max}"
                                             for n, c in cal.items()))
        return cal


# === 5. Kinematics (facts S3.1-S3.3): FK of the URDF chain, rot6d / ee6d helpers, Levenberg-Marquardt IK ============

def _origin(xyz, rpy):
    """URDF <origin>: Trans(xyz) . Rz(yaw) . Ry(pitch) . Rx(roll) (ROS URDF convention, facts S3.1)."""
    (cr, cp, cy), (sr, sp, sy) = map(math.cos, rpy), map(math.sin, rpy)    # roll, pitch, yaw
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


_O = np.stack([_origin(xyz, rpy) for _, xyz, rpy, _ in _URDF_JOINTS])  # (5, 4, 4) fixed joint origins
_O_EE = _origin(*_URDF_EE)                                                 # (4, 4)
# O_i . Rz(q) = cos(q) A_i + sin(q) B_i + C_i: Rz mixes only the first two columns of O_i (column 0 ->
# c col0 + s col1, column 1 -> c col1 - s col0), so the joint's z axis and origin stay where O_i puts them.
_A, _B, _C = np.zeros((3, 5, 4, 4))
_A[..., :2] = _O[..., :2]
_B[..., 0], _B[..., 1] = _O[..., 1], -_O[..., 0]
_C[..., 2:] = _O[..., 2:]
_LEVI_CIVITA = np.zeros((3, 3, 3))                                   # (a x b)_i = eps_ijk a_j b_k
_LEVI_CIVITA[[0, 1, 2], [1, 2, 0], [2, 0, 1]] = 1.0                  # even permutations of (0, 1, 2)
_LEVI_CIVITA[[0, 2, 1], [2, 1, 0], [1, 0, 2]] = -1.0                 # odd ones


def fk_chain(q):
    """q (N, 5) or (5,) -> T_ee (N, 4, 4), joint axes z (N, 5, 3), joint origins o (N, 5, 3) in base_link (no N for one
    q). Joint frame F_i = F_{i-1} . O_i . Rz(q_i): every URDF joint turns about its own z (axis 0 0 1)."""
    F = np.cos(q)[..., None, None] * _A + np.sin(q)[..., None, None] * _B + _C  # (..., 5, 4, 4) = O_i . Rz(q_i)
    Fj = F if q.ndim == 1 else F.swapaxes(0, 1)                      # (5, N, 4, 4) view: joint axis first
    for i in range(1, 5):                                             # in place, joint frames F_i
        Fj[i] = Fj[i - 1] @ Fj[i]
    return Fj[4] @ _O_EE, F[..., :3, 2], F[..., :3, 3]


def fk(q):
    """Forward kinematics base_link -> gripper_frame_link. q (5,) rad -> (4, 4); q (N, 5) -> (N, 4, 4)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 5:
        raise ValueError(f"fk expects 5 arm joint angles in radians ({', '.join(JOINT_NAMES)}), got shape {q.shape}")
    return fk_chain(q.reshape(-1, 5) if q.ndim > 2 else q)[0].reshape(q.shape[:-1] + (4, 4))


def rot6d_to_matrix(v):
    """(..., 6) [r00, r01, r10, r11, r20, r21] -> (..., 3, 3) by Gram-Schmidt on the two columns (docs/conventions.md
    "Actions")."""
    v = np.asarray(v, dtype=np.float64)
    a1, a2 = v[..., 0::2], v[..., 1::2]                              # (..., 3) first and second column
    n1 = np.sqrt((a1 * a1).sum(-1, keepdims=True))
    if np.any(n1 < 1e-9):
        raise ValueError("rot6d has a zero first column; expected [r00, r01, r10, r11, r20, r21] of a rotation")
    b1 = a1 / n1
    a2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    n2 = np.sqrt((a2 * a2).sum(-1, keepdims=True))
    if np.any(n2 < 1e-9):
        raise ValueError("rot6d columns are parallel; expected two independent columns of a rotation matrix")
    b2 = a2 / n2
    return np.stack([b1, b2, np.einsum("ijk,...j,...k->...i", _LEVI_CIVITA, b1, b2)], axis=-1)  # b1 b2 b1xb2


def matrix_to_rot6d(R):
    """(..., 3, 3) -> (..., 6): first two columns written row by row (docs/conventions.md "Actions")."""
    R = np.asarray(R, dtype=np.float64)
    return R[..., :, :2].reshape(R.shape[:-2] + (6,))


def pose_to_ee6d(T, gripper=0.0):
    """(..., 4, 4) pose + gripper (1 = closed) -> (..., 10) [xyz, rot6d, gripper]."""
    T = np.asarray(T, dtype=np.float64)
    g = np.broadcast_to(np.asarray(gripper, dtype=np.float64), T.shape[:-2])[..., None]
    return np.concatenate([T[..., :3, 3], matrix_to_rot6d(T[..., :3, :3]), g], -1)


def ee6d_to_pose(v):
    """(..., 10) (or the first arm of a (..., 20) action) -> ((..., 4, 4) pose, (...) gripper)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] not in (10, 20):
        raise ValueError(f"ee6d vector must have 10 (one arm) or 20 (two arms) numbers, got shape {v.shape}")
    T = np.zeros(v.shape[:-1] + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = rot6d_to_matrix(v[..., 3:9]), v[..., 0:3], 1.0
    return T, v[..., 9]


def make_pose(xyz, R=None):
    """Build a (4, 4) pose from a position and an optional rotation (default identity)."""
    T = np.eye(4)
    T[:3, 3] = xyz
    T[:3, :3] = np.eye(3) if R is None else R
    return T


def _log_so3(R):
    """Rotation matrix (3, 3) -> (rotation vector (3,), angle in rad): the log map, robust near 0 and near pi."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    ang = math.acos(max(-1.0, min(1.0, (a + e + i - 1.0) / 2.0)))
    s = math.sin(ang)
    if s > 1e-7:
        k = ang / (2.0 * s)                                          # the skew part is 2 sin(ang) axis
    elif ang < 1.0:
        k = 0.5 + ang * ang / 12.0                                   # ang / (2 sin ang) for small angles
    else:                                                            # near pi: (R + I) / 2 = axis axis^T
        B = (R + np.eye(3)) / 2.0
        j = int(np.argmax(np.diag(B)))
        return (ang * B[:, j] / math.sqrt(max(B[j, j], 1e-300))).tolist(), ang
    return [(h - f) * k, (c - g) * k, (d - b) * k], ang


def _lm(q, p_t, R_t, w, pos_tol, rot_tol, max_iters, lo, hi):
    """Levenberg-Marquardt from one seed q (5,) toward the pose (p_t, R_t) -> (q, pos_err_m, rot_err_rad, iters).
    Residual e = [p* - p ; w log(R* R^T)] (6,); analytic geometric Jacobian from the joint axes z_n and origins
    o_n: column n = [z_n x (p - o_n) ; w z_n]; step (J^T J + lam I) dq = J^T e, clipped to the joint limits; a step
    that does not lower |e|^2 is rejected and lam grows (classic LM; the damping makes it DLS). Stops well inside
    the tolerance (a tenth: the answer does not sit at its edge; quadratic convergence makes that about one step
    more), or when no decrease is possible (a limit, an infeasible orientation, an unreachable target)."""
    box = list(zip(lo.tolist(), hi.tolist()))                        # the limits as floats, for the check below

    def residual(q):                                                 # -> e, |e|^2, |p* - p|, angle, axes, p - o_n
        T, z, o = fk_chain(q)                                        # (4, 4), axes (5, 3), origins (5, 3)
        r, ang = _log_so3(R_t.dot(T[:3, :3].T))                     # rotation still to go
        ex, ey, ez = (p_t - T[:3, 3]).tolist()
        e = np.array([ex, ey, ez, w * r[0], w * r[1], w * r[2]])    # (6,) [p* - p ; w log(R* R^T)], |w r| = w ang
        return e, ex * ex + ey * ey + ez * ez + (w * ang) ** 2, math.hypot(ex, ey, ez), ang, z, T[:3, 3] - o

    q = np.minimum(np.maximum(q, lo), hi)
    e, E, pe, ang, z, d = residual(q)
    lam, it = 1e-4, 0
    while (pe >= 0.1 * pos_tol or ang >= 0.1 * rot_tol) and it < max_iters:
        it += 1
        J = np.concatenate([np.einsum("ijk,nj,nk->in", _LEVI_CIVITA, z, d), w * z.T])  # (6, 5) columns as above
        g = e.dot(J)                                                 # J^T e (5,)
        # a joint resting on a limit whose descent direction points outward is frozen (its column zeroed), so the
        # others still move instead of the whole step being distorted by clipping
        if any(v <= a or v >= b for v, (a, b) in zip(q.tolist(), box)):     # (plain floats: cheaper here)
            free = ~(((q <= lo) & (g < 0)) | ((q >= hi) & (g > 0)))
            J *= free
            g *= free
        H = J.T.dot(J)
        H.flat[::6] += lam                                           # J^T J + lam I
        dq = np.linalg.solve(H, g)                                   # (5,)
        q_new = np.minimum(np.maximum(q + dq, lo), hi)
        e_new, E_new, pe_new, ang_new, z_new, d_new = residual(q_new)
        if E_new < E:
            # no real decrease left: 1e-7 rad is far below one servo step (1.5e-3 rad), 1e-10 relative is noise
            stalled = E_new > (1.0 - 1e-10) * E or max(map(abs, dq.tolist())) < 1e-7
            q, e, E, pe, ang, z, d, lam = q_new, e_new, E_new, pe_new, ang_new, z_new, d_new, max(lam * 0.3, 1e-9)
            if stalled:
                break
        else:
            lam *= 5.0
            if lam > 1e6:
                break
    return q, pe, ang, it


# No pose lies farther from the shoulder_pan origin than the links' lengths added up (URDF origins, EE offset).
_REACH_M = float(sum(np.linalg.norm(xyz) for _, xyz, _, _ in _URDF_JOINTS[1:]) + np.linalg.norm(_URDF_EE[0]))
# Fixed restart seeds (deterministic): REST_Q, zero, and a seeded uniform spread inside the limits.
_RESTART_SEEDS = np.concatenate([REST_Q[None], np.zeros((1, 5)), np.random.default_rng(0).uniform(
    JOINT_LIMITS_RAD[:, 0] * 0.9, JOINT_LIMITS_RAD[:, 1] * 0.9, (22, 5))])


def ik(T_target, q_seed=None, rot_weight=0.1, pos_tol=5e-4, rot_tol=1e-3, max_iters=100, restarts=True,
       max_jump=None, limits=None, restart_above_m=0.0):
    """IK for gripper_frame_link: Levenberg-Marquardt from the seed, then (if that does not converge and the target
    is within reach) from fixed restart seeds, keeping the converged solution closest to the seed.
    T_target  (4, 4) pose in base_link. A 5-DOF arm cannot reach every orientation: the rotation residual is
              weighted by rot_weight (m per rad; LeRobot uses 0.01, facts S5.1; 0.1 as in facts S4.1; 0 = position
              only, rot_err_rad still reported).
    q_seed    (5,) current joints (warm start); default REST_Q.
    max_jump  if set (rad), a restart solution farther than this from q_seed (largest joint change) is refused as a
              branch flip (elbow-up/down or wrist-roll pi flips, facts S6.3): the seed-side result is returned.
    limits    (5, 2) joint limits in rad (default JOINT_LIMITS_RAD; pass the calibrated range to be stricter).
    restart_above_m  restart only when the local solve stalls farther than this from the target position (or runs
              out of iterations); default 0 = whenever the pose is not reached. Per-tick callers with policy poses
              (off the arm's 5-D pose manifold) pass a few mm, as Controller does: a least-squares projection near
              the seed is then not followed by 25 restarts.
    Returns (q (5,), info): success (pos_err_m < pos_tol and rot_weight * rot_err_rad < rot_tol), pos_err_m,
    rot_err_rad, iters (all solves), restarted, branch_flip. An unreachable target gives success=False and the
    best least-squares fit, never an exception."""
    T_target = np.asarray(T_target, dtype=np.float64)
    if T_target.shape != (4, 4) or not np.isfinite(T_target).all():
        raise ValueError(f"ik expects a finite (4, 4) pose, got shape {T_target.shape}")
    if rot_weight < 0:
        raise ValueError(f"rot_weight must be >= 0 (0 = position only), got {rot_weight}")
    q_seed = REST_Q if q_seed is None else np.asarray(q_seed, dtype=np.float64).reshape(5)
    lo, hi = (JOINT_LIMITS_RAD if limits is None else np.asarray(limits, dtype=np.float64)).T
    rtol = rot_tol / rot_weight if rot_weight > 0 else math.inf     # rotation tolerance in radians

    def solve(q0, iters=max_iters):
        return _lm(q0, T_target[:3, 3], T_target[:3, :3], rot_weight, pos_tol, rtol, iters, lo, hi)

    def cost(r):                                                     # weighted least-squares residual
        return r[1] ** 2 + (rot_weight * r[2]) ** 2

    local = best, pe, re, it = solve(q_seed)
    info = dict(success=pe < pos_tol and re < rtol, pos_err_m=pe, rot_err_rad=re, iters=it, restarted=False,
                branch_flip=False)
    if (info["success"] or not restarts or (pe < restart_above_m and it < max_iters)
            or np.linalg.norm(T_target[:3, 3] - _O[0, :3, 3]) > _REACH_M):
        return best, info                       # reached, a least-squares projection nearby, or out of reach anyway
    seeds = np.concatenate([_RESTART_SEEDS, (q_seed + 0.3 * np.sign(REST_Q - q_seed))[None]])
    runs = [solve(s, min(max_iters, 30)) for s in seeds]            # converging restarts take ~5-20 iterations
    info.update(restarted=True, iters=it + sum(r[3] for r in runs))
    ok = [r for r in runs if r[1] < pos_tol and r[2] < rtol]
    if ok:
        q, pe_k, re_k, _ = min(ok, key=lambda r: np.abs(r[0] - q_seed).max())
        if max_jump is not None and np.abs(q - q_seed).max() > max_jump:
            return best, dict(info, branch_flip=True)                # refuse; keep the seed-side local result
        return q, dict(info, success=True, pos_err_m=pe_k, rot_err_rad=re_k)
    r = min(runs, key=cost)          # nothing converged: the local fit unless a restart fits clearly better nearby
    if cost(r) < 0.5 * cost(local) and (max_jump is None or np.abs(r[0] - q_seed).max() <= max_jump):
        return r[0], dict(info, pos_err_m=r[1], rot_err_rad=r[2])
    return best, info


# === 6. Controller: ee6d chunk -> IK -> EMA (thesis §9) -> step limit -> calibrated clamp -> one SYNC_WRITE a tick ==

@dataclass
class ControlConfig:
    fps: float = 30.0             # command rate; LeRobot loops 30-60 fps (facts S2.2)
    ema_alpha: float = 0.5        # EMA on commanded joints (thesis §9; its value is not given -> ours)
    max_speed_rad_s: float = 4.5  # cap on |goal - present| per tick = this / fps (LeRobot max_relative_target,
    #                               facts S2.6); STS3215 no-load top speed 3400 step/s = 5.2 rad/s (facts S1.7)
    max_step_rad: float = None    # explicit per-tick cap (rad), overrides max_speed_rad_s
    rot_weight: float = 0.03      # IK orientation weight (m/rad): a 5-DOF arm cannot follow every orientation, so
    #                               position dominates (LeRobot 0.01, facts S5.1); 0.1 would cost ~1 mm per 0.1 rad
    ik_pos_tol: float = 5e-4      # m
    ik_rot_tol: float = 1e-3      # weighted (m) = rot_weight * rad
    branch_jump_rad: float = 0.6  # IK solutions jumping more than this from the seed are refused (branch flip), and
    #                               a last solution this far from the measured joints is no seed
    ik_restart_above_m: float = 5e-3  # IK restarts only when the warm-started solve stalls this far away
    gripper_threshold: float = 0.5  # closed when P(closed) > threshold (ee6d gripper: 1 = closed)
    max_failures: int = 5         # consecutive failed bus cycles before SafetyStop
    read_retries: int = 2         # SYNC_READ retries for the ids that failed (LeRobot num_retry=2)


def _action_poses(actions):
    """ee6d actions (..., 10|20) -> (poses (..., 4, 4), gripper (...)) of the first arm. Anything non-finite or
    without a usable rot6d is refused with SafetyStop, before a single byte is sent."""
    a = np.asarray(actions, dtype=np.float64)
    bad = np.argwhere(~np.isfinite(a))
    if a.ndim == 0 or a.shape[-1] not in (10, 20) or len(bad):
        where = f", first non-finite at index {bad[0].tolist()}" if len(bad) else ""
        raise SafetyStop(f"refusing ee6d action(s) of shape {a.shape}{where}: expected finite (..., 10|20) "
                         f"[xyz, rot6d, gripper]; nothing was sent, the arm holds its last goal")
    try:
        return ee6d_to_pose(a)
    except ValueError as e:
        raise SafetyStop(f"refusing ee6d action(s): {e}; nothing was sent, the arm holds its last goal") from None


class Controller:
    """Turns ee6d poses into goals for an SO101. The caller owns time: tick() does one cycle (read present, IK,
    filter, clamp, write) without sleeping; run_chunk() and run() pace the ticks."""

    def __init__(self, arm, cfg=None):
        if arm.cal is None:
            raise CalibrationError("the controller needs a calibrated arm (SO101(bus, calibration))")
        self.arm, self.cfg = arm, cfg or ControlConfig()
        self.limits = calibrated_limits_rad(arm.cal)                 # (5, 2) rad
        self.reset()

    def reset(self):
        self.q_ik, self.ik_ok = None, False   # last IK solution, and whether it reached its target
        self.q_ema = self.q_present = self.gripper_present = None    # EMA state, last reading
        self.goal_raw, self.failures = None, 0                       # last goal written, failed cycles in a row
        self.stats = dict(ticks=0, bus_failures=0, ik_failures=0, branch_flips=0, overload_relief=0, reseeds=0)

    def _read(self):
        raw = self.arm.read_raw(self.cfg.read_retries)
        self.q_present, self.gripper_present = raw_to_joints(raw, self.arm.cal6)
        return raw

    def observe(self):
        """Read the present state -> dict(q (5,) rad, gripper_open 0..1, ee6d (10,), raw (6,))."""
        raw, q, g = self._read(), self.q_present, self.gripper_present
        return dict(q=q, gripper_open=g, ee6d=pose_to_ee6d(fk(q), 1.0 - g), raw=raw)

    def tick(self, ee6d_action):
        """One control cycle for one ee6d pose (10,) (or a two-arm (20,) action; the first arm is used).
        Returns a dict: ok (bus cycle succeeded), q_target (IK), q_cmd, goal_raw, ik (info)."""
        cfg = self.cfg
        T, g = _action_poses(ee6d_action)
        self.stats["ticks"] += 1
        try:
            self._read()
        except BusError as e:                                        # hold the last goal (no write) and go on
            self.failures += 1
            self.stats["bus_failures"] += 1
            if self.failures >= cfg.max_failures:
                raise SafetyStop(f"{self.failures} consecutive failed bus cycles, arm stopped holding its last goal "
                                 f"(last error: {e})") from e
            return dict(ok=False, error=str(e), goal_raw=self.goal_raw)
        self.failures = 0
        faults = self.arm.faults()
        for name, errs in faults.items():
            if "input voltage error" in errs or (name != "gripper" and "overload" in errs):
                raise SafetyStop(f"servo {MOTOR_IDS[name]} ({name}) reports {', '.join(errs)}; arm stopped")
        # IK seed: the last solution keeps IK consistent tick to tick; the measured joints when it failed or has
        # drifted from them (facts S6.3), so that one unreachable target cannot leave IK on a wrong branch
        warm = self.ik_ok and np.abs(self.q_ik - self.q_present).max() <= cfg.branch_jump_rad
        self.stats["reseeds"] += self.q_ik is not None and not warm
        q_t, info = ik(T, self.q_ik if warm else self.q_present, rot_weight=cfg.rot_weight, pos_tol=cfg.ik_pos_tol,
                       rot_tol=cfg.ik_rot_tol, max_jump=cfg.branch_jump_rad if self.q_ik is not None else None,
                       limits=self.limits, restart_above_m=cfg.ik_restart_above_m)
        self.stats["ik_failures"] += not info["success"]
        self.stats["branch_flips"] += info["branch_flip"]
        self.q_ik, self.ik_ok = q_t, info["success"]
        a = cfg.ema_alpha                                            # thesis §9: q_ema <- a q_ik + (1 - a) q_ema
        self.q_ema = q_t.copy() if self.q_ema is None else a * q_t + (1.0 - a) * self.q_ema
        cap = cfg.max_step_rad if cfg.max_step_rad is not None else cfg.max_speed_rad_s / cfg.fps
        q_cmd = self.q_present + np.clip(self.q_ema - self.q_present, -cap, cap)   # step limit from the present
        q_cmd = np.clip(q_cmd, self.limits[:, 0], self.limits[:, 1])                # then the calibrated range
        grip_open = float(float(g) <= cfg.gripper_threshold)         # binary: fully open or closed
        if "overload" in faults.get("gripper", []) and grip_open < self.gripper_present:
            grip_open = self.gripper_present                         # stop squeezing: hold where the jaw is
            self.stats["overload_relief"] += 1
        self.goal_raw = self.arm.write_goal_raw(joints_to_raw(q_cmd, grip_open, self.arm.cal6))
        return dict(ok=True, q_target=q_t, q_cmd=q_cmd, goal_raw=self.goal_raw, ik=info, gripper_open_cmd=grip_open)

    def run_chunk(self, chunk, advance=None):
        """Execute an action chunk (C, 10|20) at cfg.fps, all of it checked before its first tick -> tick results.
        advance(dt) (e.g. EmulatedSO101.advance) steps a simulated clock; without it ticks follow the wall clock."""
        chunk = np.asarray(chunk, dtype=np.float64)
        _action_poses(chunk)
        dt, out, t_next = 1.0 / self.cfg.fps, [], time.monotonic()
        for action in chunk:
            out.append(self.tick(action))
            if advance is not None:
                advance(dt)
            else:
                t_next += dt
                time.sleep(max(0.0, t_next - time.monotonic()))
        return out

    def run(self, policy, seconds, advance=None):
        """Closed loop: policy(observe() dict) -> chunk (C, 10|20), each executed in full before the next observation
        (a policy that replans earlier returns a shorter chunk), for `seconds` of simulated (advance) or wall time."""
        t_end, results = time.monotonic() + seconds, []
        while (time.monotonic() < t_end) if advance is None else (len(results) < int(seconds * self.cfg.fps)):
            results += self.run_chunk(policy(self.observe()), advance)
        return results


# === 7. EmulatedSO101: six STS3215 servos behind a pyserial-like object, on a simulated clock =========================

_LIVE = ("Present_Position", "Present_Velocity", "Present_Load", "Present_Voltage", "Present_Temperature", "Status",
         "Moving")                                                     # what the emulator's servos measure
_READ_ONLY = bytearray(256)                                            # 1 where the control table is read-only
for _addr, _n, _, _access, *_ in CONTROL_TABLE.values():
    _READ_ONLY[_addr:_addr + _n] = bytes([_access == "R"]) * _n


class EmulatedSO101:
    """The six servos behind a pyserial-like port: a 256-byte control table each (memory-table defaults,
    sign-magnitude values), Present = Actual - Homing_Offset (mod 4096 unless Phase bit 4), goals clamped to
    Min/Max_Position_Limit, Torque_Enable 128 (present := 2048), Response_Status_Level; PING, READ, WRITE,
    REG_WRITE/ACTION, SYNC_READ, SYNC_WRITE (RESET is ignored).
    Simulated clock: advance(dt) moves the torqued servos toward their goals at Goal_Velocity (0 = the no-load 3400
    step/s at 7.4 V, facts S1.7) with the Acceleration ramp (100 step/s^2 per unit); realtime=True follows the wall
    clock; a read() short of bytes is a pyserial timeout of 1 ms. Faults per reply (seeded): drop, corrupt (a byte
    flipped), garbage (random bytes before it), delay (it arrives 80 ms late, after the bus stopped waiting: a stale
    reply with a valid checksum that only the bus's input-buffer reset keeps out -- the protocol has no sequence
    numbers); error_bits {id: mask} (e.g. {6: 0x20} overload), silent_ids, voltage (V). calibration: registers as
    if calibrated with it ("default" = DEFAULT_CALIBRATION, None = factory); q, gripper_open: power-on pose; actual:
    raw mechanical steps."""

    MAX_SPEED = 3400.0                                                # step/s, memory-table header (49.776 rpm, 7.4 V)

    def __init__(self, calibration="default", q=None, gripper_open=1.0, seed=0, drop=0.0, corrupt=0.0, delay=0.0,
                 garbage=0.0, error_bits=None, silent_ids=(), voltage=7.4, realtime=False, actual=None):
        self.cal = DEFAULT_CALIBRATION if calibration == "default" else calibration
        self.ids = [MOTOR_IDS[n] for n in MOTOR_NAMES]
        self.mem = {i: bytearray(256) for i in self.ids}
        for i in self.ids:
            for reg, (addr, n, sign, _, _, _, default) in CONTROL_TABLE.items():
                self.mem[i][addr:addr + n] = encode_value(reg, i if reg == "ID" else default)
        self.rng = np.random.default_rng(seed)
        self.drop, self.corrupt, self.delay, self.garbage = drop, corrupt, delay, garbage
        self.error_bits, self.silent_ids = dict(error_bits or {}), set(silent_ids)
        self.voltage, self.realtime = voltage, realtime
        self.t, self._wall, self._pending = 0.0, time.monotonic(), 0.0
        self._in, self._out, self._late, self._reg = bytearray(), bytearray(), [], {}  # _late: (arrival t, bytes)
        self.vel, self.goal_log, self.packets_in = np.zeros(6), [], 0  # step/s; goals received (t, id, raw)
        self.actual = np.full(6, 2048.0) if actual is None else np.array(actual, dtype=np.float64)
        if self.cal is not None:
            for name, i in MOTOR_IDS.items():
                c = self.cal[name]
                for reg, v in zip(("Homing_Offset", "Min_Position_Limit", "Max_Position_Limit"),
                                  (c.homing_offset, c.range_min, c.range_max)):
                    self._set(i, reg, v)
            if actual is None:
                self.set_joints(REST_Q if q is None else q, gripper_open)
        for i, p in zip(self.ids, np.rint(self._present()).tolist()):   # goal = present at power-on: no jump
            self._set(i, "Goal_Position", int(p))

    # ---- memory --------------------------------------------------------------------------------------
    def _get(self, i, reg):
        addr, n = CONTROL_TABLE[reg][:2]
        return decode_value(reg, self.mem[i][addr:addr + n])

    def _set(self, i, reg, v):
        addr, n = CONTROL_TABLE[reg][:2]
        self.mem[i][addr:addr + n] = encode_value(reg, v)

    def _all(self, reg):
        """One register of the six servos -> (6,) int."""
        return np.array([self._get(i, reg) for i in self.ids])

    def _present(self):
        """Present_Position (6,) float steps: actual - offset, wrapped to 0..4095 unless Phase bit 4 (multi-turn)."""
        p = self.actual - self._all("Homing_Offset")
        return np.where(self._all("Phase") & 0x10, p, p % STEPS)

    def _status_byte(self, i):
        v10, lo, hi = round(self.voltage * 10), self._get(i, "Min_Voltage_Limit"), self._get(i, "Max_Voltage_Limit")
        return self.error_bits.get(i, 0) | (not lo <= v10 <= hi)     # bit 0: input voltage error

    def _refresh(self, addr, n):
        """Bring the read-only registers that a READ / SYNC_READ of [addr, addr + n) covers up to date (all six)."""
        live = [r for r in _LIVE if addr < CONTROL_TABLE[r][0] + CONTROL_TABLE[r][1] and CONTROL_TABLE[r][0] < addr + n]
        pres = np.rint(self._present()).astype(int)
        for k, i in enumerate(self.ids):
            now = dict(Present_Position=pres[k], Present_Velocity=int(np.clip(np.rint(self.vel[k]), -32767, 32767)),
                       Present_Load=1000 if self.error_bits.get(i, 0) & 0x20 else 0, Present_Temperature=30,
                       Present_Voltage=int(round(self.voltage * 10)), Status=self._status_byte(i),
                       Moving=int(abs(self.vel[k]) > 0.5))
            for reg in live:
                self._set(i, reg, now[reg])

    # ---- simulated clock -------------------------------------------------------------------------------
    def now(self):
        """Simulated time in seconds (the bus measures its deadlines with it)."""
        self._sync()
        return self.t

    def _elapse(self, dt):
        """Let dt s pass. Motion is integrated lazily (at the next write, advance or state query): a bus wait made
        of many short timed-out reads costs one integration."""
        self.t += dt
        self._pending += dt

    def _sync(self, move=False):
        """Catch up with the wall clock (realtime mode); move=True: integrate the motion of the time passed."""
        if self.realtime:
            w = time.monotonic()
            self._elapse(w - self._wall)
            self._wall = w
        if move and self._pending > 0:
            dt, self._pending = self._pending, 0.0
            self._integrate(dt)

    def advance(self, dt):
        """Move the simulated clock by dt seconds (deterministic). In realtime mode: sleep dt instead."""
        if self.realtime:
            time.sleep(max(dt, 0.0))
        else:
            self._elapse(dt)
        self._sync(move=True)

    def _integrate(self, dt, h=0.005):
        enabled = self._all("Torque_Enable") == 1
        g, lo, hi = self._all("Goal_Position"), self._all("Min_Position_Limit"), self._all("Max_Position_Limit")
        target = np.where((lo == 0) & (hi == 0), g, np.clip(g, lo, hi)).astype(float)  # both 0 = multi-turn
        pres = self._present()
        if not np.any(enabled & ((np.abs(target - pres) > 1e-9) | (self.vel != 0))):
            self.vel[:] = 0.0
            return                                                     # nothing moves (holding or torque off)
        steps = max(1, int(math.ceil(dt / h)))                         # 5 ms sub-steps (17 steps at top speed)
        h = dt / steps
        vmax = np.abs(self._all("Goal_Velocity")).astype(float)
        vmax[vmax == 0] = self.MAX_SPEED
        acc = self._all("Acceleration") * 100.0
        acc[acc == 0] = 1e18                                           # 0 = no ramp
        pos = pres.copy()
        for _ in range(steps):
            err = target - pos
            # speed toward the goal, capped by vmax and by the braking distance sqrt(2 a |err|)
            v_want = np.sign(err) * np.minimum(vmax, np.sqrt(2 * acc * np.abs(err)))
            v = np.where(enabled, self.vel + np.clip(v_want - self.vel, -acc * h, acc * h), 0.0)
            over = np.abs(v * h) >= np.abs(err)                        # would pass the goal: land on it
            pos = np.where(enabled & over, target, pos + np.where(enabled, v * h, 0.0))
            self.vel = np.where(enabled & over, 0.0, v)
        self.actual += pos - pres                                      # move the mechanics by the same amount

    # ---- pyserial-like interface -------------------------------------------------------------------------
    @property
    def in_waiting(self):
        return len(self._out)

    def reset_input_buffer(self):
        self._out.clear()

    def write(self, data):
        self._sync(move=True)
        self._in += bytes(data)
        self._process()
        return len(data)

    def read(self, n=1):
        self._sync()
        got = bytes(self._out[:n])
        del self._out[:n]
        if len(got) < n:                                               # a pyserial read that timed out (1 ms)
            if self.realtime:
                time.sleep(0.001)
            else:
                self._elapse(0.001)
        while self._late and self._late[0][0] <= self.t:              # delayed replies arrive when their time comes
            self._out += self._late.pop(0)[1]
        return got

    # ---- protocol ----------------------------------------------------------------------------------------
    def _reply(self, i, params=b""):
        if i in self.silent_ids:
            return
        body = bytes([i, len(params) + 2, self._status_byte(i)]) + bytes(params)
        pkt = bytearray(b"\xff\xff" + body + bytes([checksum(body)]))
        u = self.rng.random()
        if u < self.drop:
            return
        if u < self.drop + self.corrupt:
            pkt[int(self.rng.integers(2, len(pkt)))] ^= int(self.rng.integers(1, 256))
        if self.rng.random() < self.garbage:
            self._out += bytes(self.rng.integers(0, 256, int(self.rng.integers(1, 8))).astype(np.uint8))
        if self.rng.random() < self.delay:                            # arrives 80 ms later (after the deadline)
            self._late.append((self.t + 0.08, bytes(pkt)))
        else:
            self._out += pkt

    def _write_mem(self, i, addr, data):
        if any(_READ_ONLY[addr:addr + len(data)]):                     # a write touching read-only bytes is ignored
            return
        self.mem[i][addr:addr + len(data)] = data
        if addr <= 40 < addr + len(data) and self.mem[i][40] == 128:  # Torque_Enable 128: present := 2048
            self._set(i, "Homing_Offset", half_turn_homing(self.actual[self.ids.index(i)] % STEPS - 1))
            self.mem[i][40] = 0
        if addr <= 42 < addr + len(data):                              # (Max_Torque_Limit only loads at power-on)
            self.goal_log.append((self.t, i, self._get(i, "Goal_Position")))
            if len(self.goal_log) > 200_000:                           # long simulations: keep the latest half
                del self.goal_log[:100_000]

    def _process(self):
        """Execute the complete instruction packets in the input buffer (a corrupt one is ignored, as by a servo)."""
        buf = self._in
        while (j := buf.find(b"\xff\xff")) >= 0 and len(buf) >= j + 4:
            del buf[:j]
            sid, ln = buf[2], buf[3]
            if sid == 0xFF or ln < 2:
                del buf[:1]
                continue
            if len(buf) < ln + 4:
                return
            pkt = bytes(buf[:ln + 4])
            del buf[:ln + 4]
            if checksum(pkt[2:-1]) == pkt[-1]:
                self.packets_in += 1
                self._execute(sid, pkt[4], pkt[5:-1])
        if j < 0:
            del buf[:max(len(buf) - 1, 0)]

    def _execute(self, sid, inst, p):
        targets = self.ids if sid == BROADCAST_ID else ([sid] if sid in self.ids else [])
        if inst == INST["PING"]:
            for i in targets:
                self._reply(i)
        elif (inst == INST["READ"] and sid != BROADCAST_ID) or (inst == INST["SYNC_READ"] and sid == BROADCAST_ID):
            self._refresh(p[0], p[1])
            for i in (targets if inst == INST["READ"] else [i for i in p[2:] if i in self.ids]):
                self._reply(i, self.mem[i][p[0]:p[0] + p[1]])
        elif inst in (INST["WRITE"], INST["REG_WRITE"]):
            for i in targets:
                if inst == INST["WRITE"]:
                    self._write_mem(i, p[0], p[1:])
                else:
                    self._reg[i] = (p[0], p[1:])
                if sid != BROADCAST_ID and self._get(i, "Response_Status_Level") == 1:
                    self._reply(i)
        elif inst == INST["ACTION"]:
            for i, (a, d) in self._reg.items():
                self._write_mem(i, a, d)
            self._reg.clear()
        elif inst == INST["SYNC_WRITE"] and sid == BROADCAST_ID:
            for k in range(2, len(p) - p[1], p[1] + 1):               # p = addr, n, then (id, n bytes) per servo
                if p[k] in self.ids:
                    self._write_mem(p[k], p[0], p[k + 1:k + 1 + p[1]])

    def set_joints(self, q, gripper_open=1.0):
        """Teleport the servos to a pose (URDF rad, opening 0..1): present = goal = that pose, at rest. For
        resetting a simulated episode; a real arm has no such call."""
        raw = joints_to_raw(np.asarray(q, dtype=np.float64), gripper_open, self.cal)
        self._sync(move=True)
        self.actual = raw + self._all("Homing_Offset").astype(np.float64)
        for i, r in zip(self.ids, raw.tolist()):
            self._set(i, "Goal_Position", r)
        self.vel[:] = 0.0

    def true_joints(self, calibration=None):
        """Ground-truth (q (5,) rad, gripper opening) from the present positions, without bus faults (sim, tests)."""
        self._sync(move=True)
        return raw_to_joints(self._present(), calibration or self.cal)


# === 8. Command line ==================================================================================================

def demo(ticks=120, drop=0.05, seed=0, realtime=False, print_fn=print):
    """Controller over the emulated bus with dropped/corrupted replies; returns the final tracking error (m)."""
    emu = EmulatedSO101(seed=seed, drop=drop / 2, corrupt=drop / 2, realtime=realtime)
    advance = None if realtime else emu.advance
    s = np.linspace(0.0, 1.0, ticks)[:, None]             # the chunk: FK of a smooth path from REST_Q, gripper closing
    chunk = pose_to_ee6d(fk(REST_Q + np.sin(np.pi * s) * [0.6, 0.3, -0.3, -0.2, 0.5]), (s[:, 0] > 0.5) * 1.0)
    with SO101(FeetechBus(emu), DEFAULT_CALIBRATION) as arm:
        arm.connect()
        ctl = Controller(arm)
        res = ctl.run_chunk(chunk, advance)
        ctl.run_chunk(np.repeat(chunk[-1:], 30, 0), advance)                  # settle there
        err = float(np.linalg.norm(fk(emu.true_joints()[0])[:3, 3] - chunk[-1][:3]))
        for k in range(0, ticks, max(1, ticks // 6)):
            r = res[k]
            print_fn(f"tick {k:4d}  ik pos err {r['ik']['pos_err_m'] * 1e3:6.3f} mm  goal raw {r['goal_raw'].tolist()}"
                     if r["ok"] else f"tick {k:4d}  bus cycle failed, holding last goal ({r['error'][:60]}...)")
        print_fn(f"bus stats {arm.bus.stats}  controller stats {ctl.stats}")
        print_fn(f"final tracking error {err * 1e3:.2f} mm (EE of the emulated servos vs the last target)")
    return err


def main(argv=None):
    ap = argparse.ArgumentParser(description="SO-101 driver, kinematics and emulated bus")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("ping", "read", "calibrate", "torque-off"):
        p = sub.add_parser(name)
        p.add_argument("--port", required=True, help="serial device (/dev/ttyACM0: Waveshare board) or 'emulated'")
        p.add_argument("--calibration", default=None, help="LeRobot calibration JSON (read: show deg/rad; calibrate: "
                       "write it)")
    p = sub.add_parser("fk")
    p.add_argument("q", nargs=5, type=float, help="shoulder_pan shoulder_lift elbow_flex wrist_flex wrist_roll (rad)")
    p = sub.add_parser("ik")
    p.add_argument("xyz", nargs=3, type=float, help="target position in base_link (m)")
    p.add_argument("--rot6d", nargs=6, type=float, default=None, help="target orientation; omitted = position only")
    p.add_argument("--seed", nargs=5, type=float, default=None, help="warm-start joints (rad), default REST_Q")
    p.add_argument("--rot-weight", type=float, default=0.1, help="m per rad; lower = position dominates")
    p = sub.add_parser("demo")
    p.add_argument("--emulated", action="store_true", help="required: run on the emulated bus (no hardware)")
    p.add_argument("--ticks", type=int, default=120, help="length of the demo chunk (>= 1)")
    p.add_argument("--drop", type=float, default=0.05, help="fraction of replies dropped or corrupted (0..1)")
    p.add_argument("--realtime", action="store_true", help="pace on the wall clock instead of the simulated one")
    args = ap.parse_args((sys.argv[1:] if argv is None else argv) or ["demo", "--emulated"])  # bare: the demo
    np.set_printoptions(precision=6, suppress=True)
    if args.cmd == "fk":
        T = fk(args.q)
        print(T)
        print("ee6d", pose_to_ee6d(T, 0.0)[:9])
    elif args.cmd == "ik":
        seed = np.array(args.seed) if args.seed else REST_Q
        R, w = (fk(seed)[:3, :3], 0.0) if args.rot6d is None else (rot6d_to_matrix(args.rot6d), args.rot_weight)
        q, info = ik(make_pose(args.xyz, R), seed, rot_weight=w)
        print("q", q)
        print({k: (round(v, 9) if isinstance(v, float) else v) for k, v in info.items()})
    elif args.cmd == "demo":
        if not args.emulated or args.ticks < 1 or not 0.0 <= args.drop <= 1.0:
            ap.error(f"demo needs --emulated (it never drives a real arm), --ticks >= 1 and --drop in 0..1 "
                     f"(got --ticks {args.ticks} --drop {args.drop})")
        demo(args.ticks, args.drop, realtime=args.realtime)
    else:
        cal = load_calibration(args.calibration) if args.cmd == "read" and args.calibration else None
        if args.port == "emulated":                                  # emulated servos, calibrated with the default
            arm = SO101(FeetechBus(EmulatedSO101()), cal or (DEFAULT_CALIBRATION if args.cmd == "read" else None))
        else:
            arm = SO101(FeetechBus(args.port), cal)
        if args.cmd == "ping":
            for name, v in arm.handshake().items():
                print(f"{name:14s} id {v['id']} model {v['model']} firmware {v['firmware']} "
                      f"{v['voltage_V']:.1f} V status {v['status'] or 'ok'}")
        elif args.cmd == "torque-off":
            arm.disconnect()
            print("torque off on ids 1..6")
        elif args.cmd == "read":
            raw = arm.read_raw()
            print("raw", raw.tolist())
            if arm.cal:
                q, g = raw_to_joints(raw, arm.cal)
                print("deg", np.degrees(q), "gripper", round(100 * g, 1))
                print("rad", q)
                print("ee6d", pose_to_ee6d(fk(q), 1.0 - g))
        elif args.cmd == "calibrate":
            if not args.calibration:
                ap.error("calibrate needs --calibration FILE to write the result to")
            with arm:
                arm.handshake()
                save_calibration(arm.calibrate(), args.calibration)
                print(f"wrote {args.calibration}")


if __name__ == "__main__":
    try:
        main()
    except (BusError, CalibrationError, SafetyStop, ValueError) as e:   # one line, exit code 2, like every refusal
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
