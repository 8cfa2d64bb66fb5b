"""Read ur_rtde's control script (the URScript text the client uploads on port 30003): which command id means what,
and which registers carry each command's arguments and results.

Nothing is assumed about the numbering: each command is found by the text of its block in `process_cmd` (its
textmsg or comment), and its argument registers are read from the calls in that block, so a ur_rtde that renumbers
commands or moves arguments is followed, and one whose blocks no longer match fails with ScriptError naming the
command, instead of being misread.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

#: command name -> text that marks its block in process_cmd (ur_rtde's textmsg, comment or stop message)
MARKERS = {"movej": 'textmsg("movej")', "movel": 'textmsg("movel")', "servoj": "# servoJ",
           "servo_stop": 'textmsg("servo_stop")', "speed_stop": 'textmsg("speed_stop")',
           "set_payload": 'textmsg("set_payload")', "tool_contact": "# tool_contact",
           "get_steptime": "# get_steptime", "joint_history": "# get_actual_joint_positions_history",
           "set_tcp": 'textmsg("set_tcp")', "stopl": '"stopl async="', "stopj": '"stopj async="',
           "protective_stop": 'textmsg("protective_stop")', "stop_script": "Received stop script!",
           "move_path": 'textmsg("move_path")'}
OPTIONAL = {"move_path"}  # ur_rtde's moveJ(path): carried out where the script has it (the path is injected later)

#: the arguments each command we carry out must read, in order: q/p = 6 float registers from a base, f = one float
#: register, i = one int register
EXPECTED = {"movej": "qffi", "movel": "pffi", "servoj": "qfffff", "servo_stop": "f", "speed_stop": "f",
            "set_payload": "ffff", "tool_contact": "p", "get_steptime": "", "joint_history": "i", "set_tcp": "p",
            "stopl": "fi", "stopj": "fi", "protective_stop": "", "stop_script": "", "move_path": "i"}

_READ = re.compile(r"\b(q_from_input_float_registers|pose_from_input_float_registers|read_input_float_reg|"
                   r"read_input_integer_reg)\((\d+)\)")
_WRITE = re.compile(r"\bwrite_output_(integer|float)_reg\((\d+),")
_KIND = {"q_from_input_float_registers": "q", "pose_from_input_float_registers": "p", "read_input_float_reg": "f",
         "read_input_integer_reg": "i"}


class ScriptError(ValueError):
    """The uploaded control script does not have the structure this controller understands."""


@dataclass
class Command:
    """One command of the script: its id, argument reads [(kind, register)] and result writes [(kind, register)]."""

    name: str
    id: int
    args: list[tuple[str, int]]
    results: list[tuple[str, int]]


@dataclass
class ControlScript:
    """What the controller needs from ur_rtde's script."""

    commands: dict[str, Command]
    realtime_ids: set[int]
    cmd_register: int
    ready: tuple[int, int]  # (output int register, value) written by signal_ready
    done: tuple[int, int]  # by signal_done_with_cmd
    progress_register: int  # output int register of the async progress word
    int_offset: int  # reg_offset_int: 0, or 24 with ur_rtde's upper-range flag
    float_offset: int
    known_ids: set[int] = field(default_factory=set)
    move_path: list["PathMove"] = field(default_factory=list)  # the path injected into exec_move_path(), if any

    def by_id(self) -> dict[int, Command]:
        """Commands by id."""
        return {c.id: c for c in self.commands.values()}


@dataclass
class PathMove:
    """One move of an injected path (ur_rtde's Path::toScriptCode): movej of joints or movel of a pose, with its
    acceleration, speed and blend radius."""

    kind: str
    target: list[float]
    a: float
    v: float
    r: float


_PATH_MOVE = re.compile(r"^\s*(movej|movel)\((p?)\[([^\]]*)\]\s*,\s*a\s*=\s*([-\d.eE+]+)\s*,\s*v\s*=\s*([-\d.eE+]+)"
                        r"\s*,\s*r\s*=\s*([-\d.eE+]+)\s*\)\s*$")


def parse_move_path(body: str) -> list[PathMove]:
    """The moves of exec_move_path()'s body: its movej/movel lines (signal_async_progress, textmsg and comments
    between them are the script's own); any other statement is ScriptError, as a path this controller would
    misread."""
    moves = []
    for line in body.splitlines():
        t = line.strip()
        if not t or t.startswith("#") or t.startswith("textmsg(") or t.startswith("signal_async_progress("):
            continue
        m = _PATH_MOVE.match(t)
        if not m or (m.group(1) == "movej") == bool(m.group(2)):
            raise ScriptError(f"the injected move path has a statement the virtual controller does not carry out: "
                              f"'{t[:80]}'")
        target = [float(v) for v in m.group(3).split(",")]
        if len(target) != 6:
            raise ScriptError(f"the injected move path's {m.group(1)} has {len(target)} values, not 6")
        moves.append(PathMove(m.group(1), target, float(m.group(4)), float(m.group(5)), float(m.group(6))))
    return moves


def _def_body(text: str, name: str) -> str:
    """The body of `def name(...):` up to its matching `end` (by indentation of the def line)."""
    m = re.search(rf"^([ \t]*)def {re.escape(name)}\(.*?\):[ \t]*\n", text, re.M)
    if not m:
        raise ScriptError(f"the control script has no function {name}()")
    indent = m.group(1)
    end = re.search(rf"^{indent}end\b", text[m.end():], re.M)
    if not end:
        raise ScriptError(f"the control script's {name}() has no end")
    return text[m.end():m.end() + end.start()]


def _offset(text: str, which: str) -> int:
    m = re.search(rf"reg_offset_{which}\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", text)
    if not m:
        raise ScriptError(f"the control script sets no reg_offset_{which}")
    return int(m.group(1))


def parse_control_script(text: str) -> ControlScript:
    """Parse ur_rtde's `def rtde_control():` script; ScriptError naming what is missing or changed."""
    if not re.search(r"^def rtde_control\(\):", text, re.M):
        raise ScriptError("the uploaded program is not ur_rtde's control script (no 'def rtde_control():')")
    body = _def_body(text, "process_cmd")
    defs = set(re.findall(r"^[ \t]*def (\w+)\(", text, re.M)) - {"process_cmd"}
    blocks = list(re.finditer(r"^[ \t]*(?:el)?if cmd == (\d+):", body, re.M))
    commands: dict[str, Command] = {}
    known = set()
    for k, m in enumerate(blocks):
        block = body[m.end():blocks[k + 1].start() if k + 1 < len(blocks) else len(body)]
        cid = int(m.group(1))
        known.add(cid)
        called = [f for f in re.findall(r"\b(\w+)\(", block) if f in defs and f not in _KIND]
        full = block + "".join(_def_body(text, f) for f in dict.fromkeys(called))
        for name, marker in MARKERS.items():
            if marker in block and name not in commands:
                if name == "movel" and 'textmsg("movel_fk")' in block:
                    continue
                args = [(_KIND[f], int(r)) for f, r in _READ.findall(full)]
                results = [("i" if kind == "integer" else "f", int(r)) for kind, r in _WRITE.findall(block)]
                commands[name] = Command(name, cid, args, results)
    missing = [n for n in MARKERS if n not in commands and n not in OPTIONAL]
    if missing:
        raise ScriptError(f"the control script has no block for {', '.join(missing)}: this ur_rtde version is not "
                          "supported by the virtual controller")
    for name, want in EXPECTED.items():
        if name not in commands:
            continue
        got = "".join(k for k, _ in commands[name].args)
        if got != want:
            raise ScriptError(f"the control script's {name} (command {commands[name].id}) reads registers "
                              f"{commands[name].args}, expected kinds '{want}': this ur_rtde version is not supported")
    loop = re.search(r"^[ \t]*if (cmd == \d+(?: or cmd == \d+)*):\s*\n\s*# for realtime commands", text, re.M)
    if not loop:
        raise ScriptError("the control script's main loop lists no realtime commands")
    realtime = {int(x) for x in re.findall(r"cmd == (\d+)", loop.group(1))}
    m = re.search(r"cmd = read_input_integer_reg\((\d+)\)", _def_body(text, "rtde_cmd"))
    if not m:
        raise ScriptError("the control script's rtde_cmd() reads no command register")

    def signal(name: str) -> tuple[int, int]:
        s = re.search(r"write_output_integer_reg\((\d+),\s*(-?\d+)\)", _def_body(text, name))
        if not s:
            raise ScriptError(f"the control script's {name}() writes no output register")
        return int(s.group(1)), int(s.group(2))

    p = re.search(r"write_output_integer_reg\((\d+),\s*reg_value\)", _def_body(text, "write_async_progress_register"))
    if not p:
        raise ScriptError("the control script writes no async progress register")
    path = parse_move_path(_def_body(text, "exec_move_path")) if "move_path" in commands else []
    return ControlScript(commands, realtime, int(m.group(1)), signal("signal_ready"), signal("signal_done_with_cmd"),
                         int(p.group(1)), _offset(text, "int"), _offset(text, "float"), known, path)


def progress_word(wr_count: int, op_id: int, value: int) -> int:
    """The async progress register as the script's write_async_progress_register builds it: op id in bits 24-30,
    write count in bits 16-23, bit 15 running and bits 0-14 progress when value >= 0 (value < 0: finished)."""
    word = wr_count * 65536 + op_id * 16777216
    if value >= 0:
        word += min(value, 32767) + 32768
    return word
