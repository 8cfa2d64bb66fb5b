"""The virtual UR controller's protocol layer, in process: packet layouts from the RTDE guide, the RTDE server driven
by a client written from the guide alone, the dashboard's reply formats, the control-script parser, fault specs."""
from __future__ import annotations

import struct
import threading
import time

import pytest

from robot.errors import RobotError
from robot.virtual_ur import rtde_protocol as rp
from robot.virtual_ur.dashboard import DashboardServer
from robot.virtual_ur.faults import Faults, fieldbus_names
from robot.virtual_ur.rtde_server import RTDEServer
from robot.virtual_ur.state import ControllerState
from robot.virtual_ur.urscript import ScriptError, parse_control_script, progress_word
from tests.rtde_guide_client import GuideClient


def test_header_and_type_codes_follow_the_guide():
    # RTDE guide: uint16 size (including the 3 header bytes) + uint8 type, big-endian; 'V' = 86 carries uint16 2
    assert rp.pack(rp.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == bytes([0, 5, 86, 0, 2])
    assert (rp.REQUEST_PROTOCOL_VERSION, rp.GET_URCONTROL_VERSION, rp.TEXT_MESSAGE, rp.DATA_PACKAGE,
            rp.SETUP_OUTPUTS, rp.SETUP_INPUTS, rp.START, rp.PAUSE) == (86, 118, 77, 85, 79, 73, 83, 80)
    buf = bytearray(rp.pack(rp.START) + rp.pack(rp.PAUSE, b"\x01") + b"\x00\x09")
    assert rp.split_packets(buf) == [(83, b""), (80, b"\x01")]
    assert buf == bytearray(b"\x00\x09")  # an incomplete packet stays for the next read
    with pytest.raises(rp.ProtocolError):
        rp.split_packets(bytearray(b"\x00\x01U"))


def test_recipe_packs_each_type_as_the_guide_lists_it():
    r = rp.Recipe(3, ["actual_q", "robot_mode", "runtime_state", "actual_digital_output_bits", "elbow_position"],
                  ["VECTOR6D", "INT32", "UINT32", "UINT64", "VECTOR3D"])
    v = {"actual_q": [0.1] * 6, "robot_mode": 7, "runtime_state": 2, "actual_digital_output_bits": 1 << 40,
         "elbow_position": [1.0, 2.0, 3.0]}
    payload = r.pack_values(v)
    assert payload[0] == 3 and len(payload) == 1 + 48 + 4 + 4 + 8 + 24
    assert struct.unpack(">6diIQ3d", payload[1:]) == (*[0.1] * 6, 7, 2, 1 << 40, 1.0, 2.0, 3.0)
    assert r.unpack_values(payload) == v
    assert rp.setup_reply(2, ["DOUBLE", "NOT_FOUND"]) == b"\x02DOUBLE,NOT_FOUND"
    assert rp.parse_names(b"timestamp,actual_q,") == ["timestamp", "actual_q"]  # ur_rtde's trailing comma


@pytest.fixture()
def rtde_server():
    state = ControllerState(t0=time.monotonic())
    state.output_int[0] = 42
    reserved: set[str] = set()
    srv = RTDEServer("127.0.0.1", state, (5, 12, 0, 1101534), lambda: reserved, port=0)
    yield srv, state, reserved
    srv.close()


def test_rtde_exchange_with_a_client_written_from_the_guide(rtde_server):
    srv, state, reserved = rtde_server
    c = GuideClient("127.0.0.1", srv.listener.port)
    try:
        assert c.request("V", struct.pack(">H", 2)) == b"\x01"
        assert c.request("V", struct.pack(">H", 7)) == b"\x00"
        assert struct.unpack(">IIII", c.request("v")) == (5, 12, 0, 1101534)
        rid, types = c.setup_outputs(["timestamp", "no_such_variable"], 125)
        assert (rid, types) == (0, ["DOUBLE", "NOT_FOUND"])
        names = ["timestamp", "actual_q", "runtime_state", "output_int_register_0", "safety_status_bits"]
        rid, types = c.setup_outputs(names, 125)
        assert rid == 1 and types == ["DOUBLE", "VECTOR6D", "UINT32", "INT32", "UINT32"]
        rid_in, in_types = c.setup_inputs(["input_int_register_5", "standard_digital_output_mask",
                                           "standard_digital_output"])
        assert rid_in == 1 and in_types == ["INT32", "UINT8", "UINT8"]
        assert c.request("S") == b"\x01"
        t0 = time.monotonic()
        stamps = [c.data(types)[1][0] for _ in range(40)]
        rate = 39 / (stamps[-1] - stamps[0])
        assert 100 < rate < 150, rate  # 125 Hz as asked
        assert time.monotonic() - t0 < 2.0
        rid_got, values = c.data(types)
        assert rid_got == 1 and values[8] == 42 and values[9] == 1  # output register, safety bit 0 'normal'
        c.send_inputs(rid_in, in_types, [1234, 0b10, 0b10])
        deadline = time.monotonic() + 2
        while state.input_int[5] != 1234 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert state.input_int[5] == 1234 and state.digital_out == 0b10
        assert c.request("P") == b"\x01"
    finally:
        c.close()


def test_inputs_owned_elsewhere_come_back_in_use(rtde_server):
    srv, state, reserved = rtde_server
    a, b = GuideClient("127.0.0.1", srv.listener.port), GuideClient("127.0.0.1", srv.listener.port)
    try:
        assert a.setup_inputs(["input_int_register_30"]) == (1, ["INT32"])
        assert b.setup_inputs(["input_int_register_30", "input_int_register_31"]) == (0, ["IN_USE", "INT32"])
        reserved |= fieldbus_names()
        assert b.setup_inputs(["input_double_register_0"]) == (0, ["IN_USE"])
        assert b.setup_inputs(["input_double_register_24"]) == (1, ["DOUBLE"])  # the upper range is free
        assert b.setup_inputs(["not_an_input"]) == (0, ["NOT_FOUND"])
    finally:
        a.close()
    # the owner left: its registers are free again
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline and b.setup_inputs(["input_int_register_30"])[0] == 0:
        time.sleep(0.05)
    try:
        assert b.setup_inputs(["input_int_register_30"])[1] == ["INT32"]
    finally:
        b.close()


def test_dashboard_replies():
    state = ControllerState()
    since = [time.monotonic()]
    srv = DashboardServer("127.0.0.1", state, "URSoftware 5.12.0.1101534 (Jun 10 2022)", "20185500571", "ur5e",
                          True, lambda: since[0], 0.2, lambda: None, lambda: None, port=0)
    try:
        assert srv.answer("PolyscopeVersion").startswith("URSoftware 5.12")
        assert srv.answer("robotmode") == "Robotmode: RUNNING"
        assert srv.answer("safetystatus") == "Safetystatus: NORMAL"
        assert srv.answer("is in remote control") == "true"
        assert srv.answer("get serial number").isdigit()
        assert srv.answer("programState") == "STOPPED <unnamed>"
        assert srv.answer("frobnicate") == "could not understand: 'frobnicate'"
        state.safety_mode = 3
        assert srv.answer("unlock protective stop").startswith("Cannot unlock protective stop until 5s")
        time.sleep(0.25)
        assert srv.answer("unlock protective stop") == "Protective stop releasing" and state.safety_mode == 1
        assert srv.answer("power off") == "Powering off" and srv.answer("robotmode") == "Robotmode: POWER_OFF"
        srv.answer("power on")
        assert srv.answer("robotmode") == "Robotmode: IDLE"
        srv.answer("brake release")
        assert srv.answer("robotmode") == "Robotmode: RUNNING"
        # no control loop runs here: what a reply says is already in the RTDE stream's snapshot
        state.safety_mode = 7
        state.refresh()
        state.safety_mode = 1
        assert state.snapshot(0.0)["safety_status_bits"] & 1 << 7
        srv.answer("power off")
        snap = state.snapshot(0.0)
        assert snap["robot_mode"] == 3 and snap["safety_mode"] == 1 and not snap["safety_status_bits"] & 1 << 7
        srv.answer("power on")
        srv.answer("brake release")
        assert state.snapshot(0.0)["robot_mode"] == 7
        import socket

        with socket.create_connection(("127.0.0.1", srv.listener.port), timeout=5) as s:
            f = s.makefile("rb")
            assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"
            s.sendall(b"robotmode\n")
            assert f.readline() == b"Robotmode: RUNNING\n"
    finally:
        srv.close()
    cb3 = DashboardServer("127.0.0.1", state, "URSoftware 3.15.7.106331 (Oct 12 2021)", "1", "ur5", False,
                          lambda: None, 5.0, lambda: None, lambda: None, port=0)
    try:
        assert cb3.answer("is in remote control") == "could not understand: 'is in remote control'"
    finally:
        cb3.close()


_SCRIPT = """def rtde_control():
    global reg_offset_float = # float register offset
0    global reg_offset_int = # int register offset
0
    def read_input_float_reg(register_index):
        return read_input_float_register(register_index + reg_offset_float)
    end
    def write_async_progress_register(value):
        write_output_integer_reg(2, reg_value)
    end
    def signal_ready():
        write_output_integer_reg(0, 1)
    end
    def signal_done_with_cmd():
        write_output_integer_reg(0, 2)
    end
    def exec_stopl_stopj(cmd, message):
      deceleration_rate = read_input_float_reg(0)
      async = read_input_integer_reg(1)
    end
    def rtde_cmd():
      cmd = read_input_integer_reg(0)
      return cmd
    end
    def process_cmd(cmd):
        if cmd == 7:
            textmsg("movej")
            q = q_from_input_float_registers(0)
            velocity = read_input_float_reg(6)
            acceleration = read_input_float_reg(7)
            async = read_input_integer_reg(1)
        elif cmd == 3:
            textmsg("movel")
            pose = pose_from_input_float_registers(0)
            velocity = read_input_float_reg(6)
            acceleration = read_input_float_reg(7)
            async = read_input_integer_reg(1)
        elif cmd == 11:
            # servoJ
            q = q_from_input_float_registers(0)
            a = read_input_float_reg(6)
            b = read_input_float_reg(7)
            c = read_input_float_reg(8)
            d = read_input_float_reg(9)
            e = read_input_float_reg(10)
        elif cmd == 15:
            textmsg("speed_stop")
            deceleration_rate = read_input_float_reg(0)
        elif cmd == 16:
            textmsg("servo_stop")
            deceleration_rate = read_input_float_reg(0)
        elif cmd == 17:
            textmsg("set_payload")
            m = read_input_float_reg(0)
            x = read_input_float_reg(1)
            y = read_input_float_reg(2)
            z = read_input_float_reg(3)
        elif cmd == 25:
            # tool_contact
            direction = pose_from_input_float_registers(0)
            write_output_integer_reg(1, time_steps)
        elif cmd == 26:
            # get_steptime
            write_output_float_reg(0, step_time)
        elif cmd == 27:
            # get_actual_joint_positions_history
            steps = read_input_integer_reg(1)
        elif cmd == 29:
            textmsg("set_tcp")
            pose = pose_from_input_float_registers(0)
        elif cmd == 31:
            textmsg("protective_stop")
        elif cmd == 33:
            exec_stopl_stopj(cmd, "stopl async=")
        elif cmd == 34:
            exec_stopl_stopj(cmd, "stopj async=")
        elif cmd == 255:
            textmsg("Received stop script!")
        end
    end
        while keep_running:
            cmd = rtde_cmd()
            if cmd == 11 or cmd == 25 or cmd == 26:
                # for realtime commands simply process and signal ready.
                keep_running = process_cmd(cmd)
            end
        end
end
"""


def test_script_parser_follows_the_numbering_in_the_text():
    s = parse_control_script(_SCRIPT)
    assert s.commands["movej"].id == 7  # renumbered: read from the text, not assumed
    assert s.commands["movej"].args == [("q", 0), ("f", 6), ("f", 7), ("i", 1)]
    assert s.commands["stopj"].args == [("f", 0), ("i", 1)]  # through exec_stopl_stopj
    assert s.commands["tool_contact"].results == [("i", 1)]
    assert s.realtime_ids == {11, 25, 26} and s.ready == (0, 1) and s.done == (0, 2)
    assert s.progress_register == 2 and s.int_offset == 0 and s.float_offset == 0
    assert parse_control_script(_SCRIPT.replace("# float register offset\n0", "# float register offset\n24")
                                ).float_offset == 24


def test_script_parser_fails_loudly_on_a_changed_script():
    with pytest.raises(ScriptError, match="no block for movel"):
        parse_control_script(_SCRIPT.replace('textmsg("movel")', 'textmsg("move_linear")'))
    with pytest.raises(ScriptError, match="movej .* reads registers"):
        parse_control_script(_SCRIPT.replace("acceleration = read_input_float_reg(7)\n            async = "
                                             "read_input_integer_reg(1)\n        elif cmd == 3",
                                             "acceleration = read_input_float_reg(7)\n        elif cmd == 3"))
    with pytest.raises(ScriptError, match="not ur_rtde's control script"):
        parse_control_script("def other():\n  movej([0,0,0,0,0,0])\nend\n")


def test_injected_move_path_is_read_move_by_move_and_anything_else_refused():
    from robot.virtual_ur.urscript import parse_move_path

    body = """        textmsg("exec_move_path")
        # inject move path
\tsignal_async_progress(0)
\tmovej([2.52351,-2.53783,2.24671,-1.91229,-1.00774,-0.629323],a=1,v=0.5,r=0.02)
\tsignal_async_progress(1)
\tmovej([2.52351,-2.43783,2.24671,-1.91229,-1.00774,-0.6],a=1.4,v=1.05,r=0)
"""
    moves = parse_move_path(body)
    assert [m.kind for m in moves] == ["movej", "movej"]
    assert moves[0].target[0] == 2.52351 and moves[0].r == 0.02 and (moves[1].a, moves[1].v) == (1.4, 1.05)
    assert parse_move_path('textmsg("exec_move_path")\n# inject move path\n') == []
    with pytest.raises(ScriptError, match="does not carry out: 'set_digital_out"):
        parse_move_path(body + "\tset_digital_out(0, True)\n")
    with pytest.raises(ScriptError, match="does not carry out"):
        parse_move_path("\tmovej(p[0.1,0.2,0.3,0,3.14,0],a=1,v=0.5,r=0)\n")  # a pose given to movej
    with pytest.raises(ScriptError, match="has 5 values"):
        parse_move_path("\tmovej([1,2,3,4,5],a=1,v=0.5,r=0)\n")


def test_progress_word_layout():
    assert progress_word(3, 5, 0) == 3 * 65536 + 5 * 16777216 + 32768  # started: running bit
    assert progress_word(4, 5, -1) == 4 * 65536 + 5 * 16777216  # finished


def test_fault_specs():
    f = Faults.parse(["protective-stop@2", "fieldbus-registers", "drop-socket"])
    assert f.at_move == {"protective-stop": 2, "drop-socket": 1} and f.fieldbus
    assert f.on_move() == ["drop-socket"] and f.on_move() == ["protective-stop"] and f.on_move() == []
    assert "input_int_register_23" in f.reserved_inputs() and "input_int_register_24" not in f.reserved_inputs()
    for bad in ("melt", "estop@0", "fieldbus-registers@3"):
        with pytest.raises(RobotError):
            Faults.parse([bad])
