"""The message database (hil/bus/x80hil.dbc) and the codec around it (hil/bus/wire.py)."""
from __future__ import annotations

import random
import shutil
import struct
import subprocess
import sys

import can
import cantools
import pytest

from hil.bus import wire


def test_dbc_is_package_data_and_strict():
    path = wire.dbc_path()
    assert path.is_file()
    db = cantools.database.load_file(str(path), strict=True)
    names = [m.name for m in db.messages]
    for required in ("MotorCmdLeft", "MotorCmdRight", "EncoderFeedback", "CurrentFeedback",
                     "PlantStatus", "FirmwareStatus", "Step", "HilControl", "TruthIndex"):
        assert required in names
    ids = [m.frame_id for m in db.messages]
    assert len(set(ids)) == len(ids)
    assert all(m.length == 8 and not m.is_extended_frame and m.frame_id < 0x800 for m in db.messages)


def _extremes(msg):
    lo = {s.name: s.minimum for s in msg.signals}
    hi = {s.name: s.maximum for s in msg.signals}
    return lo, hi


@pytest.mark.parametrize("name", [m.name for m in wire.database().messages])
def test_every_message_round_trips_at_its_range_limits(name):
    for values in _extremes(wire.message(name)):
        got_name, got = wire.decode(wire.encode(name, **values))
        assert got_name == name
        for k, v in values.items():
            assert got[k] == pytest.approx(v, abs=wire.message(name).get_signal_by_name(k).scale)


def test_setpoints_travel_as_exact_q16():
    rng = random.Random(1)
    for _ in range(2000):
        q = rng.randint(-64 * 65536, 64 * 65536)
        msg = wire.encode("MotorCmdLeft", Setpoint=wire.q_to_phys(q), Mode=0, Counter=1, StepIndex=2)
        _, sig = wire.decode(msg)
        assert wire.phys_to_q(sig["Setpoint"]) == q


def test_truth_values_are_float32():
    import numpy as np
    for x in (0.1 + 0.2, -1.0 / 3.0, 4.3, 123456.789012345678):
        _, sig = wire.decode(wire.encode("TruthTimeDistance", TimeOffset=0.0, Distance=x))
        assert sig["Distance"] == float(np.float32(x))
    # Q16 voltages (|V| < 256) are exact in float32, so the record's V_a is the firmware's own.
    v = -786431 / 65536
    _, sig = wire.decode(wire.encode("TruthVoltage", Left=v, Right=-v))
    assert (sig["Left"], sig["Right"]) == (v, -v)


def test_encoding_is_strict():
    with pytest.raises(wire.WireError, match="Setpoint"):
        wire.encode("MotorCmdLeft", Setpoint=64.5, Mode=0, Counter=0, StepIndex=0)
    with pytest.raises(wire.WireError):
        wire.encode("MotorCmdLeft", Setpoint=1.0, Mode=0, Counter=0)              # missing signal
    with pytest.raises(wire.WireError):
        wire.encode("MotorCmdLeft", Setpoint=1.0, Mode=0, Counter=0, StepIndex=0, Extra=1)
    with pytest.raises(wire.WireError, match="AdcLeft"):
        wire.encode("CurrentFeedback", AdcLeft=4096, AdcRight=0, StepIndex=0, AppliedAgeLeft=0,
                    AppliedAgeRight=0)
    with pytest.raises(wire.WireError):
        wire.encode("MotorCmdLeft", Setpoint=1.0, Mode=3, Counter=0, StepIndex=0)  # no such mode


def test_decoding_checks_length_id_and_range():
    good = wire.encode("CurrentFeedback", AdcLeft=100, AdcRight=200, StepIndex=7, AppliedAgeLeft=0,
                       AppliedAgeRight=0)
    with pytest.raises(wire.WireError, match="data bytes"):
        wire.decode(can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data[:6]))
    with pytest.raises(wire.WireError, match="unknown"):
        wire.decode(can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8)))
    with pytest.raises(wire.WireError):
        wire.decode(can.Message(arbitration_id=good.arbitration_id, is_extended_id=True, data=good.data))
    cmd = bytearray(wire.encode("MotorCmdLeft", Setpoint=1.0, Mode=0, Counter=0, StepIndex=0).data)
    cmd[0:4] = (80 * 65536).to_bytes(4, "little", signed=True)   # 80 V: outside the DBC range
    with pytest.raises(wire.WireError, match="Setpoint"):
        wire.decode(can.Message(arbitration_id=wire.frame_id("MotorCmdLeft"), is_extended_id=False, data=cmd))


@pytest.mark.parametrize("value", [float("nan"), float("-nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("name", list(wire.TRUTH_VALUES))
def test_a_non_finite_float_on_the_wire_is_refused(name, value):
    """Every float signal (the truth frames): a NaN passes cantools' range checks, so decode
    refuses it itself."""
    m = wire.message(name)
    floats = [s for s in m.signals if s.is_float]
    assert floats
    for target in floats:
        raw = bytearray(wire.encode(name, **{s.name: 0 for s in m.signals}).data)
        start = target.start // 8
        raw[start:start + 4] = struct.pack("<f", value)
        with pytest.raises(wire.WireError, match=target.name):
            wire.decode(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=raw))


def test_filters_name_exact_ids():
    f = wire.filters("Step", "MotorCmdLeft")
    assert [x["can_id"] for x in f] == [0x011, 0x101] and all(x["can_mask"] == 0x7FF for x in f)


C_MAIN = r"""
#include <stdio.h>
#include <string.h>
#include "x80hil.h"
int main(void) {
    uint8_t buf[8];
    struct x80hil_motor_cmd_left_t cmd;
    memset(&cmd, 0, sizeof cmd);
    cmd.setpoint = x80hil_motor_cmd_left_setpoint_encode(-11.5);
    cmd.mode = 1; cmd.counter = 200; cmd.step_index = 65000;
    if (x80hil_motor_cmd_left_pack(buf, &cmd, sizeof buf) != 8) return 1;
    for (int i = 0; i < 8; i++) printf("%02x", buf[i]);
    printf(" ");
    struct x80hil_truth_time_distance_t td;
    td.time_offset = 0.0f;
    td.distance = 4.3f;
    if (x80hil_truth_time_distance_pack(buf, &td, sizeof buf) != 8) return 2;
    for (int i = 0; i < 8; i++) printf("%02x", buf[i]);
    struct x80hil_current_feedback_t cf;
    if (x80hil_current_feedback_unpack(&cf, (const uint8_t *)"CF_BYTES", 8) != 0) return 3;
    printf(" %u %u %u %u %u\n", cf.adc_left, cf.adc_right, (unsigned)cf.step_index, cf.applied_age_left,
           cf.applied_age_right);
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_generated_c_compiles_and_agrees_with_python(tmp_path):
    dbc = tmp_path / "x80hil.dbc"
    dbc.write_text(wire.dbc_path().read_text())
    subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", str(dbc), "-o", str(tmp_path)],
                   check=True, capture_output=True)
    assert (tmp_path / "x80hil.c").exists() and (tmp_path / "x80hil.h").exists()
    cf = wire.encode("CurrentFeedback", AdcLeft=100, AdcRight=200, StepIndex=7, AppliedAgeLeft=1,
                     AppliedAgeRight=15).data      # Python packs, C unpacks
    (tmp_path / "main.c").write_text(C_MAIN.replace("CF_BYTES", "".join(f"\\x{b:02x}" for b in cf)))
    exe = tmp_path / "wire_c"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-o", str(exe),
                    str(tmp_path / "main.c"), str(tmp_path / "x80hil.c")],
                   check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split()
    py_cmd = wire.encode("MotorCmdLeft", Setpoint=-11.5, Mode=1, Counter=200, StepIndex=65000).data.hex()
    py_td = wire.encode("TruthTimeDistance", TimeOffset=0.0, Distance=4.3).data.hex()
    assert out[0] == py_cmd
    assert out[1] == py_td
    assert out[2:] == ["100", "200", "7", "1", "15"]
