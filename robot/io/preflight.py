"""The preflight checks of a UR before anything moves (reachable, firmware, Remote Control, robot and safety mode,
model, free input registers, TCP and payload, camera), each problem with its fix: `python -m robot.preflight` prints
them, `--check` on the commands stops before the first motion when one fails."""
from __future__ import annotations

import re
from collections.abc import Callable

import numpy as np

from robot.backends.rtde import RobotConnectError
from robot.errors import RobotError

Check = tuple[str, bool, str]  # (name, ok, detail or fix)


def run_checks(ip: str, robot_model: str, upper_registers: bool = False, camera: str | None = None,
               camera_file: str | None = None, T_tool0_tcp: np.ndarray | None = None,
               report: Callable[[Check], None] = lambda c: None) -> list[Check]:
    """Every check in order; a failed connection ends the list early (nothing further can be asked)."""
    import dashboard_client
    import rtde_receive

    from robot.backends.rtde import SAFETY_MODES, ur_to_pose
    from robot.backends.rtde_probe import registers_in_use
    from robot.arms.ur_models import MODELS, dh_fk

    out: list[Check] = []

    def add(name: str, ok: bool, text: str) -> None:
        out.append((name, ok, text))
        report(out[-1])

    d = dashboard_client.DashboardClient(ip)
    try:
        d.connect()
    except RuntimeError as e:
        add("dashboard", False, f"cannot reach the dashboard server at {ip}:29999 ({str(e).splitlines()[0]}): check "
                                "the cable, the IP (ping it) and that the controller has booted")
        return out
    try:
        version = d.polyscopeVersion()
        m = re.search(r"(\d+)\.(\d+)\.(\d+)", version)
        major, minor = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
        e_series = major >= 5
        ok = (major, minor) >= (3, 4)
        add("firmware", ok, f"{version.strip()}: {'e-Series, 500 Hz' if e_series else 'CB3, 125 Hz'}" if ok else
            f"{version.strip()}: RTDE needs CB3 3.4 or later: update the controller software")
        if e_series:
            remote = d.isInRemoteControl()
            add("remote control", remote, "on" if remote else "off: switch the robot to Remote Control on the pendant "
                "(enable it under Settings > System > Remote Control first)")
        mode = d.robotmode().strip()
        add("robot mode", "RUNNING" in mode, mode if "RUNNING" in mode else
            f"{mode}: power the arm on and release the brakes (pendant, or dashboard 'power on', 'brake release')")
        safety = d.safetystatus().strip()
        add("safety mode", "NORMAL" in safety or "REDUCED" in safety, safety if "NORMAL" in safety else
            f"{safety}: clear it on the pendant (a protective stop: find the cause, then 'unlock protective stop')")
    finally:
        d.disconnect()
    try:
        r = rtde_receive.RTDEReceiveInterface(ip)
    except RuntimeError as e:
        add("rtde", False, f"cannot open RTDE at {ip}:30004 ({str(e).splitlines()[0]}): check the network")
        return out
    try:
        q = np.asarray(r.getActualQ(), float)
        T_tcp = ur_to_pose(r.getActualTCPPose())
        T_tool0_tcp = np.eye(4) if T_tool0_tcp is None else T_tool0_tcp
        # nothing set the TCP: the pendant's is in effect, either none (flange) or the configured one
        flanges = {"none": T_tcp[:3, 3], "the configured one": (T_tcp @ np.linalg.inv(T_tool0_tcp))[:3, 3]}
        fits = {n: min((float(np.linalg.norm(dh_fk(n, q)[:3, 3] - p)), k) for k, p in flanges.items())
                for n in MODELS}
        best = min(fits, key=lambda n: fits[n][0])
        err, tcp_kind = fits[robot_model]
        ok = err <= 0.01 and err <= 2 * fits[best][0] + 1e-3
        add("model", ok, f"{robot_model}: the flange matches it within {1000 * err:.1f} mm" if ok else
            f"the flange is {1000 * err:.0f} mm from the {robot_model} model's, {1000 * fits[best][0]:.0f} mm from "
            f"the {best}'s: use --robot-model {best}, or check the pendant's TCP")
        add("tcp", True, f"the pendant's TCP is {tcp_kind if ok else 'unknown'} (configured tcp_offset "
            + ", ".join(f"{v:.3f}" for v in T_tool0_tcp[:3, 3]) + " m; the pick sets it with setTcp)")
        try:
            payload = float(r.getPayload())
            add("payload", True, f"{payload:.2f} kg set on the robot: it must match the tool and what it carries")
        except (RuntimeError, AttributeError):
            add("payload", True, "not reported by this controller")
        mode = int(r.getSafetyMode())
        if mode not in (1, 2):
            add("safety (rtde)", False, f"{SAFETY_MODES.get(mode, mode)}: clear it on the pendant")
    finally:
        r.disconnect()
    first = 24 if upper_registers else 0
    taken = registers_in_use(ip, first, first + 23)
    add("registers", not taken, f"input registers {first}-{first + 23} are free" if not taken else
        f"input registers {first}-{first + 23} are in use by a fieldbus adapter or URCap ({len(taken)} of them): "
        + ("rerun with --rtde-upper-registers" if not upper_registers else "free them on the pendant (disable "
           "EtherNet/IP, PROFINET, MODBUS or the URCap)"))
    if camera:
        from robot.io.camera import load_camera_file, open_camera

        try:
            cam = open_camera(camera)
            try:
                img = cam.read()
            finally:
                cam.close()
            info = load_camera_file(camera_file) if camera_file else None
            if info is not None and img.shape[:2] != (info.height, info.width):
                add("camera", False, f"{camera} gives {img.shape[1]}x{img.shape[0]} frames, the camera file is for "
                                     f"{info.width}x{info.height}: recalibrate or set the camera's resolution")
            else:
                add("camera", True, f"{camera}: {img.shape[1]}x{img.shape[0]} frames")
        except RobotError as e:
            add("camera", False, str(e))
    return out


class PreflightFailed(RobotConnectError):
    """A preflight check failed: the cell must be fixed first (exit 1, not bad input)."""


def require_preflight(config, camera: str | None = None, camera_file: str | None = None,
                      log: Callable[[str], None] = lambda s: None) -> list[Check]:
    """Run every check for an `RTDEConfig` (each logged as a line); raise PreflightFailed naming each failed check
    and its fix, before anything connects to move."""
    checks = run_checks(config.robot_ip, config.robot_model, config.upper_registers, camera, camera_file,
                        config.T_tool0_tcp, report=lambda c: log(format_check(c)))
    failed = [c for c in checks if not c[1]]
    if failed:
        raise PreflightFailed(f"preflight: {len(failed)} of {len(checks)} checks failed, nothing moved: "
                              + "; ".join(f"{n}: {t}" for n, _, t in failed))
    log(f"preflight: {len(checks)}/{len(checks)} checks passed")
    return checks


def format_check(c: Check) -> str:
    """One check as the line the preflight prints."""
    return f"{'ok  ' if c[1] else 'FAIL'} {c[0]}: {c[2]}"


def check_check_arg(args) -> None:
    """--check runs a real robot's preflight: refused with any other backend (nothing there to check)."""
    if getattr(args, "check", False) and getattr(args, "backend", None) != "rtde":
        raise RobotError("--check runs the preflight of a real robot: use it with --backend rtde")


def add_check_arg(p) -> None:
    """`--check` on a command that can drive a real robot."""
    p.add_argument("--check", action="store_true", help="rtde: run the preflight checks (python -m robot.preflight) "
                   "first and stop, moving nothing, when one fails")
