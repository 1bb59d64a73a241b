"""Machinery, not the thesis: the Feetech STS3215 serial protocol (control table, sign-magnitude values, packets,
status parser) and FeetechBus, one request/response at a time over a pyserial(-like) port. robot.py drives the
SO-101 through it; nothing here is in the thesis.

"facts Sn.n" is a section of docs/facts.md (part S); "memory table" is Feetech's STS3215 memory table V3.6
(tests/fixtures/so101/sts3215_memory_table_feetech_v3.6.csv); "protocol manual" is Feetech's Serial Bus Smart
Control Servo Communication Protocol Manual V1.01; "LeRobot <file>" is a file of LeRobot 0.6.1 (PyPI lerobot/).
"""
import threading
import time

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


