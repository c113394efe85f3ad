"""`linkfuse configure` and capture.live.set_config: keys come from the DBC, bad input is refused
before anything is sent, a silent node is a timeout, and the CLI reports each ACK.
(The end-to-end path against the mount application is in hil_tests/test_virtual_mount.py.)"""

from __future__ import annotations

import struct
import threading

import can
import pytest

from linkfuse.capture.live import config_keys, set_config
from linkfuse.cli import main
from linkfuse.protocol import BatchDecoder


def test_keys_come_from_the_dbc():
    keys = config_keys(BatchDecoder())
    assert keys["TIMING_MASTER"] == 7 and keys["GYRO_NOISE_RAD_S"] == 48
    assert keys["L1_LENGTH_M"] == 64 and keys["L2_IMU_Y_M"] == 64 + 32 + 9


def test_unknown_key_is_refused_before_sending_and_a_silent_node_times_out():
    bus = can.Bus(interface="virtual", channel="cfg-a", receive_own_messages=False)
    spy = can.Bus(interface="virtual", channel="cfg-a")
    try:
        with pytest.raises(ValueError, match="unknown configuration keys"):
            set_config(bus, BatchDecoder(), 1, {"L3_LENGTH_M": 0.2})
        assert spy.recv(timeout=0.1) is None
        with pytest.raises(TimeoutError, match="no ACK for L1_LENGTH_M"):
            set_config(bus, BatchDecoder(), 1, {"L1_LENGTH_M": 0.2}, timeout_s=0.2)
    finally:
        bus.shutdown()
        spy.shutdown()


def test_cli_sends_each_key_and_reports_the_acks(capsys):
    """A stand-in node on a virtual bus answers OK, and BAD_ARGUMENT for a negative mass."""
    dec = BatchDecoder()
    p = dec.protocol
    node = can.Bus(interface="virtual", channel="cfg-b")
    got = []

    def answer():
        cmd = p.by_name["COMMAND"]
        ack = p.by_name["ACK"]
        for _ in range(3):
            m = node.recv(timeout=2)
            if m is None:
                return
            c = cmd.decode(m.data, decode_choices=False)
            value = struct.unpack("<f", struct.pack("<I", int(c["arg"])))[0]
            got.append((int(c["opcode"]), int(c["arg2"]), value))
            bad = int(c["arg2"]) == config_keys(dec)["L1_MASS_KG"] and value < 0
            fid, data, _ = p.encode("ACK", dict(opcode=c["opcode"], token=c["token"], result=2 if bad else 0,
                                               value=0x1234), 1)
            node.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    t = threading.Thread(target=answer)
    t.start()
    rc = main(["configure", "--interface", "virtual", "--channel", "cfg-b", "--node", "1",
               "--set", "l2_length_m=0.31", "--set", "L1_MASS_KG=-1", "--save"])
    t.join()
    node.shutdown()
    out = capsys.readouterr().out
    assert rc == 1  # one key refused
    assert "L2_LENGTH_M" in out and "OK" in out and "BAD_ARGUMENT" in out and "SAVE_CONFIG" in out
    keys = config_keys(dec)
    assert got[0][:2] == (5, keys["L2_LENGTH_M"]) and abs(got[0][2] - 0.31) < 1e-6
    assert got[2][0] == 9  # SAVE_CONFIG


def test_cli_input_errors(capsys):
    assert main(["configure", "--set", "L2_LENGTH_M"]) == 2
    assert main(["configure"]) == 2
    assert main(["configure", "--set", "L2_LENGTH_M=0.3"]) == 2  # no bus given
    err = capsys.readouterr().err
    assert "KEY=NUMBER" in err and "nothing to send" in err and "give the bus" in err
    assert main(["configure", "--list"]) == 0
    assert "L2_IMU_Y_M" in capsys.readouterr().out


def test_rig_model_applies_to_filter_parameters_like_the_node():
    from linkfuse import _core
    from linkfuse.fusion import apply_rig_model

    p = apply_rig_model(_core.default_params(2), {"L2_LENGTH_M": 0.31, "L1_IMU_Y_M": 0.01, "MAG_NOISE_UT": 0.9,
                                                  "TORQUE_PSD_N2M2S": 0.004})
    assert p["links"][1]["length_m"] == 0.31 and p["links"][0]["length_m"] == 0.25
    assert p["imu"][0]["pos_link_m"] == [0.25, 0.01]
    assert p["mag_a"][0]["pos_link_m"] == [0.23, 0.02] and p["mag_b"][0]["pos_link_m"] == [0.23, 0.0]
    assert p["mag_noise_uT"] == p["mag_b_noise_uT"] == 0.9 and p["torque_psd_N2m2s"] == 0.004
    _core.PlanarEkf2(p)  # the binding takes them
    with pytest.raises(ValueError, match="unknown key L3_LENGTH_M"):
        apply_rig_model(_core.default_params(2), {"L3_LENGTH_M": 0.2})
    with pytest.raises(ValueError, match="unknown key L1_COLOUR"):
        apply_rig_model(_core.default_params(2), {"L1_COLOUR": 1})
    keys = config_keys(BatchDecoder())
    options = ("MAG_MODEL", "GYRO_SCALE", "ACCEL_OFFSET")
    rig_keys = {k: (1.0 if k in options else 0.1) for k, v in keys.items() if v >= 48}
    assert set(options) | {"FIELD_VAR_PER_M", "JOINT_LIMIT_SIGMA_RAD", "TORQUE_PSD_N2M2S", "L2_IMU_Y_M"} <= set(rig_keys)
    apply_rig_model(_core.default_params(2), rig_keys)  # every DBC rig key is known here


def test_filter_options_switch_the_sensor_set_like_the_node():
    """MAG_MODEL / FIELD_VAR_PER_M / GYRO_SCALE / ACCEL_OFFSET change the node's sensor set (the
    rest of it is kept); a code outside its set is refused; options=False (a method asked for
    explicitly) leaves the sensor set alone."""
    from linkfuse import _core
    from linkfuse.fusion import NODE_METHOD, SENSOR_SETS, apply_rig_model, make_filter

    base = _core.default_params(2)
    base["sensors"] = {**base["sensors"], **SENSOR_SETS[NODE_METHOD]}
    p = apply_rig_model(base, {"MAG_MODEL": 3, "FIELD_VAR_PER_M": 0.5, "GYRO_SCALE": 0, "ACCEL_OFFSET": 1,
                               "JOINT_LIMIT_SIGMA_RAD": 0.01})
    s = p["sensors"]
    assert (s["mag_model"], s["estimate_gyro_scale"], s["estimate_accel_offset"]) == ("field", False, True)
    assert s["rest_zeroing"] and s["adaptive_rate_noise"] and s["mag_source"] == "pair"
    assert p["field_heading_var_per_m"] == 0.5 and p["joint_limit_sigma_rad"] == 0.01
    assert make_filter(p).dim == 12  # the calibration build, as on the node
    kept = apply_rig_model(base, {"MAG_MODEL": 1, "ACCEL_OFFSET": 1}, options=False)
    assert kept["sensors"] == base["sensors"]
    for bad in ({"MAG_MODEL": 4}, {"MAG_MODEL": 1.5}, {"GYRO_SCALE": 2}, {"ACCEL_OFFSET": -1}):
        with pytest.raises(ValueError, match="want one of"):
            apply_rig_model(base, bad)
