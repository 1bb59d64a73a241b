"""Machinery, not the thesis: EmulatedSO101, six STS3215 servos behind a pyserial-like object on a simulated clock,
so that robot.py's FeetechBus, SO101 and Controller run unchanged without hardware (tests, sim.py, bench.py,
`python robot.py demo --emulated`, `--port emulated`).

"facts Sn.n" is a section of docs/facts.md (part S); "memory table" is Feetech's STS3215 memory table V3.6.
"""
import functools
import math
import time

import numpy as np

from machinery.calibration import (DEFAULT_CALIBRATION, MOTOR_IDS, MOTOR_NAMES, STEPS, half_turn_homing,
                                   joints_to_raw, raw_to_joints)
from machinery.feetech import BROADCAST_ID, CONTROL_TABLE, INST, checksum, decode_value, encode_value

# Power-on pose (URDF rad): robot.py's ready pose REST_Q (tests/test_robot.py holds the two equal).
POWER_ON_Q = np.array([0.0, -0.5, 0.5, 1.2, 0.0])

# === EmulatedSO101: six STS3215 servos behind a pyserial-like object, on a simulated clock =========================

_LIVE = ("Present_Position", "Present_Velocity", "Present_Load", "Present_Voltage", "Present_Temperature", "Status",
         "Moving")                                                     # what the emulator's servos measure
_READ_ONLY = bytearray(256)                                            # 1 where the control table is read-only
for _addr, _n, _, _access, *_ in CONTROL_TABLE.values():
    _READ_ONLY[_addr:_addr + _n] = bytes([_access == "R"]) * _n
_REGS_AT = [tuple(r for r, (a, n, *_) in CONTROL_TABLE.items() if a <= k < a + n) for k in range(256)]  # per byte


@functools.lru_cache(maxsize=None)
def _live_in(addr, n):
    """The measured registers (_LIVE) that a READ of [addr, addr + n) covers, in _LIVE order."""
    return [r for r in _LIVE if addr < CONTROL_TABLE[r][0] + CONTROL_TABLE[r][1] and CONTROL_TABLE[r][0] < addr + n]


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
        # decoded registers {(id, reg): value}: the servo loop reads the same registers thousands of times a second
        # of simulated time; every write to self.mem goes through _set / _write_mem, which forget what it touches
        self._decoded = {}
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
                self.set_joints(POWER_ON_Q if q is None else q, gripper_open)
        for i, p in zip(self.ids, np.rint(self._present()).tolist()):   # goal = present at power-on: no jump
            self._set(i, "Goal_Position", int(p))

    # ---- memory --------------------------------------------------------------------------------------
    def _get(self, i, reg):
        v = self._decoded.get((i, reg))
        if v is None:
            addr, n = CONTROL_TABLE[reg][:2]
            v = self._decoded[i, reg] = decode_value(reg, self.mem[i][addr:addr + n])
        return v

    def _set(self, i, reg, v):
        addr, n = CONTROL_TABLE[reg][:2]
        self.mem[i][addr:addr + n] = encode_value(reg, v)
        self._forget(i, addr, n)

    def _forget(self, i, addr, n):
        """Drop the decoded registers of servo i that overlap the bytes [addr, addr + n) just written."""
        for k in range(addr, min(addr + n, 256)):
            for reg in _REGS_AT[k]:
                self._decoded.pop((i, reg), None)
                self._decoded.pop((None, reg), None)                   # _all's six values

    def _all(self, reg):
        """One register of the six servos -> (6,) int (read-only: it is cached, as _get's values are)."""
        v = self._decoded.get((None, reg))
        if v is None:
            v = self._decoded[None, reg] = np.array([self._get(i, reg) for i in self.ids])
            v.flags.writeable = False
        return v

    def _present(self):
        """Present_Position (6,) float steps: actual - offset, wrapped to 0..4095 unless Phase bit 4 (multi-turn)."""
        p = self.actual - self._all("Homing_Offset")
        return np.where(self._all("Phase") & 0x10, p, p % STEPS)

    def _status_byte(self, i):
        v10, lo, hi = round(self.voltage * 10), self._get(i, "Min_Voltage_Limit"), self._get(i, "Max_Voltage_Limit")
        return self.error_bits.get(i, 0) | (not lo <= v10 <= hi)     # bit 0: input voltage error

    def _refresh(self, addr, n):
        """Bring the read-only registers that a READ / SYNC_READ of [addr, addr + n) covers up to date (all six)."""
        live = _live_in(addr, n)
        pres = np.rint(self._present()).astype(int)
        now = dict(Present_Position=lambda k, i: pres[k],       # measured only when read (one a tick, mostly)
                   Present_Velocity=lambda k, i: int(np.clip(np.rint(self.vel[k]), -32767, 32767)),
                   Present_Load=lambda k, i: 1000 if self.error_bits.get(i, 0) & 0x20 else 0,
                   Present_Temperature=lambda k, i: 30, Present_Voltage=lambda k, i: int(round(self.voltage * 10)),
                   Status=lambda k, i: self._status_byte(i), Moving=lambda k, i: int(abs(self.vel[k]) > 0.5))
        for k, i in enumerate(self.ids):
            for reg in live:
                self._set(i, reg, now[reg](k, i))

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
        # servo by servo on plain floats (numpy's per-call cost dwarfs six numbers), operation for operation
        pos, vel = pres.tolist(), self.vel.tolist()
        for k, (on, tk, vm, ak) in enumerate(zip(enabled.tolist(), target.tolist(), vmax.tolist(), acc.tolist())):
            p, v = pos[k], vel[k]
            if not on:                                                 # torque off: nothing drives it
                p, v = p + 0.0, 0.0
            elif p == tk and v == 0.0:                                 # holding its goal: every sub-step lands on it
                p, v = tk, 0.0
            else:
                for _ in range(steps):
                    err = tk - p
                    # speed toward the goal, capped by vmax and by the braking distance sqrt(2 a |err|)
                    v_want = ((err > 0) - (err < 0)) * min(vm, math.sqrt(2 * ak * abs(err)))
                    v = v + min(max(v_want - v, -ak * h), ak * h)
                    if abs(v * h) >= abs(err):                         # would pass the goal: land on it
                        p, v = tk, 0.0
                    else:
                        p = p + v * h
            pos[k], vel[k] = p, v
        self.vel = np.array(vel)
        self.actual += np.array(pos) - pres                            # move the mechanics by the same amount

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
        self._forget(i, addr, len(data))
        if addr <= 40 < addr + len(data) and self.mem[i][40] == 128:  # Torque_Enable 128: present := 2048
            self._set(i, "Homing_Offset", half_turn_homing(self.actual[self.ids.index(i)] % STEPS - 1))
            self._set(i, "Torque_Enable", 0)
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
