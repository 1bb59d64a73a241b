"""Machinery, not the thesis: the SO-101 follower arm on a FeetechBus -- handshake, LeRobot's configuration and the
calibration written into the servos, health checks, torque on/off, Present_Position reads and Goal_Position
writes, the interactive calibration. robot.py's Controller drives an SO101; a dry run sends no write at all.

"facts Sn.n" is a section of docs/facts.md (part S); "LeRobot <file>" is a file of LeRobot 0.6.1 (PyPI lerobot/).
"""
import sys
import threading
import time

import numpy as np

from machinery.calibration import (MOTOR_IDS, MOTOR_NAMES, CalibrationError, MotorCalibration, check_calibration,
                                   half_turn_homing, raw_to_joints, stack_calibration, sweep_range)
from machinery.feetech import MODEL_STS3215, BusError, FeetechBus, ServoError, decode_error

# === The arm: connect, configure, calibrate, torque, goals (facts S2.2-S2.6, S6.2) =================================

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
