"""``tofcell status``: the running cell's health, read over Modbus, for the technician.

It reads the ``status`` and ``health`` blocks (:mod:`.registers`) with the same client
as ``tofcell plc`` (:class:`~.plc.PlcPoller`), two reads (each block one consistent
snapshot), and prints them for a person: bits, fault codes and enums by name, values
in their units (the registers' integers scaled back: 0.01 fps, us -> ms, 0.1 mm,
0.01 deg). ``--json`` prints the decoded blocks as one JSON object instead. No
connection (or a server that refuses the reads) is a :class:`~.plc.PlcError`: one
line and exit 2.
"""

from __future__ import annotations

import asyncio
import json
import sys
from typing import Any

from tofcell.app.reasons import Reason
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.plc import PlcError, PlcPoller

__all__ = ["describe_health", "read_health", "show_status"]

#: the reasons that are frames lost (the others: frames processed that gave no objects)
_LOST = (Reason.STARTING, Reason.OVERRUN, Reason.DROPPED, Reason.TIMEOUT, Reason.BAD_FRAME)


async def read_health(plc: PlcPoller) -> dict[str, Any]:
    """``{"status": {...}, "health": {...} or None, "link": {...} or None, "camera":
    {...} or None}``: the blocks decoded by field name (health None from a cell whose
    protocol has no health block, < 3; link None before protocol 4; camera None
    before protocol 5)."""
    status = await plc.status()
    health: dict[str, int] | None = None
    link: dict[str, int] | None = None
    camera: dict[str, int] | None = None
    if status["protocol_version"] >= 5:
        regs = await plc.read(rm.CAMERA.base, rm.CAMERA.size)
        camera = rm.decode(rm.CAMERA, regs, plc.order)
    if status["protocol_version"] >= 3:
        regs = await plc.read(rm.HEALTH.base, rm.HEALTH.size)
        health = rm.decode(rm.HEALTH, regs, plc.order)
    if status["protocol_version"] >= 4:
        regs = await plc.read(rm.LINK.base, rm.LINK.size)
        link = rm.decode(rm.LINK, regs, plc.order)
    return {"status": status, "health": health, "link": link, "camera": camera}


def _names(s: dict[str, Any]) -> dict[str, Any]:
    """The bits and codes of the blocks by name (for --json)."""
    bits = rm.StatusBit(s["status"]["status_bits"])
    out: dict[str, Any] = {
        "status_bits": [b.name.lower() for b in rm.StatusBit if b in bits and b.name],
        "fault": _enum_name(rm.FaultCode, s["status"]["fault_code"]),
    }
    if s["health"] is not None:
        out["camera_state"] = _enum_name(rm.CameraCode, s["health"]["camera_state"])
    if s.get("camera") is not None:
        for k in ("camera_fault", "camera_last_fault"):
            out[k] = _enum_name(rm.CameraFaultCode, s["camera"][k])
    return out


def _enum_name(
    cls: type[rm.FaultCode] | type[rm.CameraCode] | type[rm.CameraFaultCode], v: int
) -> str:
    try:
        return cls(v).name.lower()
    except ValueError:
        return f"unknown ({v})"


def _ms(us: int) -> str:
    return f"{us / 1000:.2f} ms"


def _signed(v: int, scale: float, unit: str, digits: int) -> str:
    if v == rm.NOT_MEASURED_I16:
        return "not measured"
    return f"{v * scale:+.{digits}f} {unit}"


def describe_health(s: dict[str, Any], where: str = "") -> str:
    """The blocks of :func:`read_health` as lines for a person."""
    st, h = s["status"], s["health"]
    names = _names(s)
    up = int(st["uptime_s"])
    lines = [
        f"tofcell{' at ' + where if where else ''}: protocol {st['protocol_version']}, "
        f"up {up // 3600}:{up // 60 % 60:02d}:{up % 60:02d}, heartbeat {st['heartbeat']}",
        f"fault:        {names['fault']}",
        f"status bits:  {', '.join(names['status_bits']) or 'none'}",
    ]
    lines.append(
        f"frames:       {st['frame_counter']} processed, {st['frames_lost']} lost; "
        f"objects in view {st['objects_in_view']}, belt {st['belt_speed_mm_s']} mm/s"
    )
    if h is None:
        lines.append(
            f"health:       not served by this cell (protocol {st['protocol_version']} < 3)"
        )
    else:
        lost = [f"{r.value} {h[f'frames_{r.value}']}" for r in _LOST if h[f"frames_{r.value}"]]
        unusable = [
            f"{r.value} {h[f'frames_{r.value}']}"
            for r in Reason
            if r not in _LOST and h[f"frames_{r.value}"]
        ]
        pct = ", ".join(f"p{p} {_ms(h[f'frame_p{p}_us'])}" for p in rm.PERCENTILES)
        lat = ", ".join(f"p{p} {_ms(h[f'latency_p{p}_us'])}" for p in rm.PERCENTILES)
        log_ok = "ok" if st["status_bits"] & rm.StatusBit.LOGGING_OK else "NOT OK (drops or errors)"
        lines += [
            f"frame rate:   {h['fps_0p01'] / 100:.2f} fps (status at frame {h['status_counter']})",
            f"loop time:    {pct} per frame",
            f"latency:      {lat} (arrival to outputs)",
            f"dropped:      {', '.join(lost) or 'none'} (by reason)",
            f"unusable:     {', '.join(unusable) or 'none'}",
            f"camera:       {names['camera_state']}, {h['camera_faults']} faults"
            + (
                f"; fault {names['camera_fault']}, last {names['camera_last_fault']}, "
                f"{s['camera']['camera_reconnects']} reconnects"
                if s.get("camera") is not None
                else ""
            ),
            f"queues:       capture {h['capture_queue_depth']}/{h['capture_queue_capacity']}, "
            f"log {h['log_queue_depth']}/{h['log_queue_capacity']}, fullest output "
            f"{h['sink_queue_max_permille'] / 10:.1f} %, results for the PLC "
            f"{st['queue_depth']}/{st['queue_capacity']}; {h['sink_drops']} events dropped",
            f"logging:      {log_ok}, {h['log_written_mb']} MB written, {h['log_faults']} faults",
            f"PLC:          {st['clients']} connected ({h['connections']} connections since "
            f"start), last result {st['last_result_id']}, acked {st['acked_result_id']}, "
            f"{st['overrun_count']} overruns",
            "drift:        height "
            + _signed(st["drift_offset_0p1mm"], 0.1, "mm", 1)
            + ", tilt "
            + _signed(st["drift_tilt_0p01deg"], 0.01, "deg", 2)
            + ", across "
            + _signed(h["drift_lateral_0p1mm"], 0.1, "mm", 1)
            + ", yaw "
            + _signed(h["drift_yaw_0p01deg"], 0.01, "deg", 2)
            + f" ({st['calibration_checks']} checks)",
        ]
    k = s.get("link")
    if k is not None:
        last = k["last_exception"]
        exc = f" (last FC{last >> 8:02d} exception {last & 0xFF:02d})" if last else ""
        lines.append(
            f"Modbus link: {k['requests']} requests, {k['exceptions']} exceptions{exc}, "
            f"{k['frames_discarded']} frames for another unit id; closed: "
            f"{k['closed_malformed']} malformed, {k['closed_idle']} idle, "
            f"{k['closed_displaced']} displaced; {k['refused_allow']} refused (allow); "
            f"limit {k['max_connections']} connections, idle timeout {k['idle_timeout_s']} s"
        )
    doubt = bool(st["status_bits"] & rm.StatusBit.RESULTS_IN_DOUBT)
    lines.append(
        f"in doubt:     {'YES: the camera moved, recalibrate' if doubt else 'no'} "
        f"({st['results_flagged']} results flagged, {st['results_withheld']} withheld)"
    )
    return "\n".join(lines)


async def show_status(args: Any) -> int:
    """``tofcell status``: read once (or every ``--watch`` seconds until Ctrl-C) and
    print; 0, or PlcError (exit 2) when the cell does not answer."""
    plc = PlcPoller(args.host, args.port, args.unit, args.word_order)
    where = f"{args.host}:{args.port}"
    try:
        await plc.connect()
        warning = await plc.check_word_order()
        if warning:
            sys.stderr.write(f"tofcell: warning: {warning}\n")
        while True:
            if args.watch and not plc.client.connected:
                # the cell closed it (modbus.idle_timeout_s shorter than --watch)
                plc.close()
                plc = PlcPoller(args.host, args.port, args.unit, args.word_order)
                await plc.connect()
            s = await read_health(plc)
            if args.json:
                sys.stdout.write(json.dumps({**s, "names": _names(s)}) + "\n")
            else:
                sys.stdout.write(describe_health(s, where) + "\n")
            sys.stdout.flush()
            if not args.watch:
                return 0
            await asyncio.sleep(args.watch)
            if not args.json:
                sys.stdout.write("\n")
    except PlcError as e:
        raise PlcError(f"status: {e}") from None
    finally:
        plc.close()
