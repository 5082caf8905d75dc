"""The Modbus interface with real pymodbus clients against the real server on 127.0.0.1:
the register map, golden tables, every field of a result in both word orders, the
handshake, exceptions, commands, and the generated documents."""

from __future__ import annotations

import asyncio
import csv
import io
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from tofcell.app.records import Result
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.docs import registers_markdown
from tofcell.app.sinks.modbus.image import (
    FrameUpdate,
    RegisterImage,
    StatusUpdate,
    result_values,
)
from tofcell.app.sinks.modbus.plc import PlcError, PlcPoller
from tofcell.app.sinks.modbus.registers import RegType, WordOrder
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.app.tracking import TrackResult

DOCS = Path(__file__).resolve().parents[1] / "docs"


def fixed_result() -> Result:
    """A result with every field set to something a wrong decoding would change."""
    track = TrackResult(
        track_id=70001,
        t_first_ns=5_000_000_000,
        t_last_ns=123_456_789_000_000,
        n_frames=42,
        n_whole=30,
        kind="box",
        length_m=0.41249,
        width_m=0.2876,
        height_m=0.1534,
        volume_m3=0.41249 * 0.2876 * 0.1534,
        yaw_deg=-37.26,
        x_m=-0.1234,
        y_m=0.0876,
        speed_m_s=0.2468,
        heading_deg=1.5,
        quality=0.8766,
        truncated=False,
    )
    return Result(track, class_id=3, class_name="clamp", confidence=0.912)


#: the result block of fixed_result() with result id 1, as the PLC reads it (ABCD)
GOLDEN_ABCD = [
    1,  # result_valid
    0,
    1,  # result_id 1
    0x0001,
    0x1171,  # track_id 70001
    3,  # class_id
    912,  # confidence_permille
    412,
    288,
    153,  # length, width, height mm
    0,
    18198,  # volume_cm3 18198
    65535,
    65413,  # x_mm -123
    0,
    88,  # y_mm 88
    65163,  # yaw -373 (0.1 deg)
    15,  # heading 15 (0.1 deg)
    247,  # speed mm/s
    0x075B,
    0xCD15,  # t_last_ms 123456789 = 0x075B_CD15
    877,  # quality permille
    5,  # flags BOX | CLASSIFIED
    42,  # n_frames
]


def _swap_pairs(regs: list[int]) -> list[int]:
    """The CDAB version of the golden table: every 32-bit pair swapped."""
    out = list(regs)
    for f in rm.RESULT.fields:
        if f.count == 2:
            a = f.offset
            out[a], out[a + 1] = out[a + 1], out[a]
    return out


def test_golden_table_of_a_fixed_result() -> None:
    # the literal table catches an off-by-one in the layout, a wrong unit or rounding
    values = {"result_valid": 1, "result_id": 1, **result_values(fixed_result())}
    assert rm.encode(rm.RESULT, values, WordOrder.ABCD) == GOLDEN_ABCD
    assert rm.encode(rm.RESULT, values, WordOrder.CDAB) == _swap_pairs(GOLDEN_ABCD)
    assert len(GOLDEN_ABCD) == rm.RESULT.size <= rm.MAX_READ_COUNT


def test_layout_addresses_are_the_documented_ones() -> None:
    # the addresses a PLC program is written against: a change here is a new protocol
    assert rm.STATUS.address("heartbeat") == 3
    assert rm.STATUS.address("frame_counter") == 4
    assert rm.RESULT.address("result_valid") == 100
    assert rm.RESULT.address("result_id") == 101
    assert rm.RESULT.address("length_mm") == 107
    assert rm.ACK.address("ack_result_id") == 200
    assert rm.COMMANDS.address("command") == 210
    assert rm.LIVE_SLOT.address("track_id", 1) == 303 + 11


@pytest.mark.parametrize("tp", list(RegType))
@pytest.mark.parametrize("order", list(WordOrder))
def test_values_round_trip_at_their_limits(tp: RegType, order: WordOrder) -> None:
    for v in (tp.lo, tp.lo + 1, -1 if tp.lo < 0 else 1, 0, tp.hi - 1, tp.hi):
        regs = rm.to_registers(tp, v, order)
        assert all(0 <= r <= 0xFFFF for r in regs) and len(regs) == tp.n_regs
        assert rm.from_registers(tp, regs, order) == v
    with pytest.raises(ValueError, match="outside"):
        rm.to_registers(tp, tp.hi + 1, order)
    assert rm.saturate(tp, tp.hi + 10.0) == (tp.hi, True)
    assert rm.saturate(tp, float("nan")) == (0, True)


@pytest.fixture(params=["ABCD", "CDAB"])
def server(request: pytest.FixtureRequest) -> Iterator[ModbusServer]:
    srv = ModbusServer(
        ModbusSection(port=0, word_order=request.param, queue_depth=4, drain_timeout_s=0.0)
    )
    srv.start()
    srv.running(model_loaded=True)
    yield srv
    srv.stop()


def run_plc(srv: ModbusServer, coro_fn, unit_id: int = 1):
    async def main():
        async with PlcPoller(*srv.address, unit_id=unit_id, order=srv.section.word_order) as p:
            return await coro_fn(p)

    return asyncio.run(main())


def queued(srv: ModbusServer) -> int:
    """Results waiting, read on the server's loop (the image lives there)."""
    return int(srv.run_on_loop(lambda: len(srv.image.queue)))


def wait_until(cond, timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def test_every_field_decodes_to_the_pipelines_values(server: ModbusServer) -> None:
    r = fixed_result()
    server.submit_result(result_values(r))
    t = r.track

    async def read_both(p: PlcPoller):
        return await p.result(fc=3), await p.result(fc=4)

    wait_until(lambda: queued(server) == 1)
    hr, ir = run_plc(server, read_both)
    assert hr == ir  # the same data as holding and as input registers
    assert hr is not None
    expected = {
        "result_valid": 1,
        "result_id": 1,
        "track_id": t.track_id,
        "class_id": 3,
        "confidence_permille": round(1000 * 0.912),
        "length_mm": round(1000 * t.length_m),
        "width_mm": round(1000 * t.width_m),
        "height_mm": round(1000 * t.height_m),
        "volume_cm3": round(1e6 * t.volume_m3),
        "x_mm": round(1000 * t.x_m),
        "y_mm": round(1000 * t.y_m),
        "yaw_0p1deg": round(10 * t.yaw_deg),
        "heading_0p1deg": round(10 * t.heading_deg),
        "speed_mm_s": round(1000 * t.speed_m_s),
        "t_last_ms": (t.t_last_ns // 1_000_000) % 2**32,
        "quality_permille": round(1000 * t.quality),
        "flags": int(rm.ResultFlag.BOX | rm.ResultFlag.CLASSIFIED),
        "n_frames": t.n_frames,
    }
    assert hr == expected
    assert hr["x_mm"] < 0 and hr["yaw_0p1deg"] < 0  # signed values survive either order


def test_raw_registers_on_the_wire_are_the_golden_table(server: ModbusServer) -> None:
    server.submit_result(result_values(fixed_result()))
    wait_until(lambda: queued(server) == 1)
    regs = run_plc(server, lambda p: p.read(rm.RESULT.base, rm.RESULT.size))
    golden = list(GOLDEN_ABCD)
    assert regs == (golden if server.section.word_order == "ABCD" else _swap_pairs(golden))


def test_handshake_presents_in_order_and_takes_on_ack(server: ModbusServer) -> None:
    base = result_values(fixed_result())
    for k in range(3):
        server.submit_result({**base, "track_id": 100 + k})

    async def plc(p: PlcPoller):
        first = await p.result()
        again = await p.result()  # not acked: the same record
        await p.ack(first["result_id"])
        await p.ack(first["result_id"])  # a repeated ack (reply lost): harmless
        second = await p.take()
        third = await p.take()
        none = await p.result()
        status = await p.status()
        return first, again, second, third, none, status

    wait_until(lambda: queued(server) == 3)
    first, again, second, third, none, status = run_plc(server, plc)
    assert first == again
    assert [first["result_id"], second["result_id"], third["result_id"]] == [1, 2, 3]
    assert [first["track_id"], second["track_id"], third["track_id"]] == [100, 101, 102]
    assert none is None
    assert status["acked_result_id"] == 3 and status["last_result_id"] == 3
    assert status["queue_depth"] == 0
    assert not status["status_bits"] & rm.StatusBit.RESULT_VALID


def test_bad_acks_get_exception_03_and_change_nothing(server: ModbusServer) -> None:
    base = result_values(fixed_result())
    server.submit_result(base)
    server.submit_result(base)
    order = WordOrder(server.section.word_order)

    async def plc(p: PlcPoller):
        codes = []
        for rid in (2, 0, 99, 2**32 - 1):  # not the presented one (1)
            rr = await p.client.write_registers(
                rm.ACK.base, rm.to_registers(RegType.U32, rid, order), device_id=1
            )
            codes.append(rr.exception_code if rr.isError() else None)
        # half of the pair, either half
        for a in (rm.ACK.base, rm.ACK.base + 1):
            rr = await p.client.write_register(a, 1, device_id=1)
            codes.append(rr.exception_code if rr.isError() else None)
        return codes, await p.result()

    wait_until(lambda: queued(server) == 2)
    codes, head = run_plc(server, plc)
    assert codes == [3] * 6
    assert head is not None and head["result_id"] == 1  # nothing was taken


def test_writes_to_read_only_registers_get_exception_02(server: ModbusServer) -> None:
    async def plc(p: PlcPoller):
        codes = []
        for a in (0, 3, 100, 101, 123, 150, 202, 209, 213, 300, 303, 390, 391, 1000, 65535):
            rr = await p.client.write_register(a, 7, device_id=1)
            codes.append(rr.exception_code if rr.isError() else None)
        # a multiple write that starts in a writable block and runs past it
        rr = await p.client.write_registers(rm.COMMANDS.base, [0, 0, 0, 0], device_id=1)
        codes.append(rr.exception_code if rr.isError() else None)
        return codes, await p.status()

    codes, status = run_plc(server, plc)
    assert codes == [2] * 16
    assert status["protocol_version"] == rm.PROTOCOL_VERSION  # the status is intact


def test_reads_outside_the_map_and_other_functions_are_refused(server: ModbusServer) -> None:
    async def plc(p: PlcPoller):
        c = p.client
        out = []
        # (0-39 is one run of blocks since the camera block at 36: the first gap is
        # after the health block)
        gaps = ((rm.HEALTH.end, 1), (90, 20), (120, 10), (391, 1), (5000, 3))  # and past the end
        for a, n in gaps:
            rr = await c.read_holding_registers(a, count=n, device_id=1)
            out.append(rr.exception_code if rr.isError() else None)
        for call in (
            c.read_coils(0, count=1, device_id=1),
            c.read_discrete_inputs(0, count=1, device_id=1),
            c.write_coil(0, True, device_id=1),
        ):
            rr = await call
            out.append(rr.exception_code if rr.isError() else None)
        return out

    assert run_plc(server, plc) == [2, 2, 2, 2, 2, 1, 1, 1]


def test_fc23_and_counts_out_of_range_are_refused_and_change_nothing(
    server: ModbusServer,
) -> None:
    server.submit_result(result_values(fixed_result()))
    order = WordOrder(server.section.word_order)

    async def plc(p: PlcPoller):
        c = p.client
        ack = rm.to_registers(RegType.U32, 1, order)
        fc23 = await c.readwrite_registers(
            read_address=0, read_count=1, write_address=rm.ACK.base, values=ack, device_id=1
        )
        counts = []
        for n in (126, 0):
            try:
                rr = await c.read_holding_registers(0, count=n, device_id=1)
                counts.append(rr.exception_code if rr.isError() else None)
            except Exception:  # noqa: BLE001 - pymodbus' client may refuse to send it
                counts.append("not sent")
        return fc23.exception_code, counts, await p.result()

    wait_until(lambda: queued(server) == 1)
    code, counts, head = run_plc(server, plc)
    assert code == 1
    assert head is not None and head["result_id"] == 1  # the FC23 ack was not applied
    assert all(c in (1, "not sent") for c in counts)


def test_stopping_logs_the_results_the_plc_did_not_take(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, "tofcell.modbus")
    srv = ModbusServer(ModbusSection(port=0, drain_timeout_s=0.2))
    srv.start()
    for _ in range(3):
        srv.submit_result(result_values(fixed_result()))
    wait_until(lambda: queued(srv) == 3)
    run_plc(srv, lambda p: p.status())  # a PLC was there, and left them
    srv.stop()
    lost = [r for r in caplog.records if "did not take" in r.getMessage()]
    assert len(lost) == 1 and lost[0].levelno == logging.WARNING
    assert "3 results the PLC did not take, lost: ids 1, 2, 3" in lost[0].getMessage()


def test_full_queue_pushes_out_the_oldest_behind_the_head_counted(
    server: ModbusServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, "tofcell.modbus")
    base = result_values(fixed_result())
    for k in range(7):  # capacity 4: results 2, 3, 4 are pushed out
        server.submit_result({**base, "track_id": k + 1})
    wait_until(lambda: server.run_on_loop(lambda: server.image.queue.last_id) == 7)

    async def plc(p: PlcPoller):
        s0 = await p.status()
        got = []
        while (r := await p.take()) is not None:
            got.append(r["result_id"])
        await p.command(rm.Command.RESET_COUNTERS)
        return s0, got, await p.status()

    s0, got, s1 = run_plc(server, plc)
    assert got == [1, 5, 6, 7]  # the head (1) never changed under the PLC
    assert s0["overrun_count"] == 3 and s0["status_bits"] & rm.StatusBit.OVERRUN
    assert server.run_on_loop(lambda: list(server.image.lost)) == [2, 3, 4]
    for rid in (2, 3, 4):
        assert f"result {rid} lost" in caplog.text
    assert s1["overrun_count"] == 0 and not s1["status_bits"] & rm.StatusBit.OVERRUN


def test_commands_reach_the_loop_and_bad_values_get_03(server: ModbusServer) -> None:
    checks: list[int] = []
    speeds: list[float | None] = []
    order = WordOrder(server.section.word_order)
    addr = rm.COMMANDS.address

    async def before(p: PlcPoller):
        # written while the cell calibrates: no loop takes commands yet
        await p.write(addr("belt_speed_override"), [1, 300])
        await p.command(rm.Command.CHECK_CALIBRATION)

    run_plc(server, before)
    server.set_command_handlers(lambda: checks.append(1), speeds.append)
    wait_until(lambda: len(speeds) == 1)
    assert speeds == [0.3] and checks == [1]  # passed on when the loop came
    speeds.clear()
    checks.clear()

    async def plc(p: PlcPoller):
        c = p.client
        codes = []
        for a, v in (
            (addr("command"), 3),  # no such command
            (addr("belt_speed_override"), 2),
            (addr("belt_speed_plc_mm_s"), rm.to_registers(RegType.I16, 6000, order)[0]),
        ):
            rr = await c.write_register(a, v, device_id=1)
            codes.append(rr.exception_code)
        # a multiple write with one bad value is refused whole
        rr = await c.write_registers(addr("command"), [2, 1, 9999], device_id=1)
        codes.append(rr.exception_code)
        await p.write(addr("belt_speed_override"), [0])
        await p.command(rm.Command.CHECK_CALIBRATION)
        speed = rm.to_registers(RegType.I16, -250, order)[0]
        await p.write(addr("belt_speed_override"), [1, speed])
        s_on = await p.status()
        await p.write(addr("belt_speed_override"), [0])
        return codes, s_on, await p.status()

    codes, s_on, s_off = run_plc(server, plc)
    assert codes == [3, 3, 3, 3]
    wait_until(lambda: len(speeds) == 3)
    assert checks == [1]
    assert speeds == [None, -0.25, None]
    assert (
        s_on["belt_speed_mm_s"] == -250 and s_on["status_bits"] & rm.StatusBit.BELT_SPEED_FROM_PLC
    )
    assert s_on["status_bits"] & rm.StatusBit.BELT_MOVING
    assert not s_off["status_bits"] & rm.StatusBit.BELT_SPEED_FROM_PLC


def test_heartbeat_advances_and_status_tells_no_frames() -> None:
    with ModbusServer(ModbusSection(port=0, heartbeat_period_s=0.05)) as srv:

        async def plc(p: PlcPoller):
            a = await p.status()
            await asyncio.sleep(0.5)
            return a, await p.status()

        a, b = run_plc(srv, plc)
        srv.running(model_loaded=False)
        wait_until(lambda: srv.run_on_loop(lambda: srv.image.running))
        c = run_plc(srv, lambda p: p.status())
    assert b["heartbeat"] - a["heartbeat"] >= 3  # >= 10 Hz on a busy machine too
    assert a["fault_code"] == rm.FaultCode.NOT_RUNNING
    assert a["status_bits"] & rm.StatusBit.FAULT and not a["status_bits"] & rm.StatusBit.CALIBRATED
    assert c["status_bits"] & rm.StatusBit.CALIBRATED
    assert c["fault_code"] == rm.FaultCode.NO_FRAMES  # calibrated, but no frame yet
    assert not c["status_bits"] & rm.StatusBit.MODEL_LOADED
    assert b["clients"] == 1


def test_unit_id_and_allow_list() -> None:
    with ModbusServer(ModbusSection(port=0, unit_id=7)) as srv:

        async def plc(p: PlcPoller):
            # another unit id: discarded unanswered (a timeout), the connection goes on
            try:
                other = await asyncio.wait_for(
                    p.client.read_holding_registers(0, count=1, device_id=8), 0.5
                )
                answered = not other.isError()
            except (TimeoutError, ModbusException):
                answered = False
            own = await p.client.read_holding_registers(0, count=1, device_id=7)
            link = rm.decode(rm.LINK, await p.read(rm.LINK.base, rm.LINK.size), p.order)
            return answered, own.registers, link["frames_discarded"]

        assert run_plc(srv, plc, unit_id=7) == (False, [rm.PROTOCOL_VERSION], 1)
    with ModbusServer(ModbusSection(port=0, allow=("10.1.2.3",))) as srv:

        async def refused() -> bool:
            c = AsyncModbusTcpClient(srv.address[0], port=srv.address[1], timeout=0.5, retries=0)
            await c.connect()
            await asyncio.sleep(0.2)  # the server closes it
            try:
                rr = await c.read_holding_registers(0, count=1, device_id=1)
                return rr.isError()
            except Exception:  # noqa: BLE001 - any failure to read is the point
                return True
            finally:
                c.close()

        assert asyncio.run(refused())
        assert srv.run_on_loop(lambda: srv.image.clients) == 0


def test_a_port_in_use_is_one_clear_error() -> None:
    with ModbusServer(ModbusSection(port=0)) as first:
        second = ModbusServer(ModbusSection(port=first.address[1]))
        with pytest.raises(Exception, match=f"cannot listen on 127.0.0.1:{first.address[1]}"):
            second.start()


def test_plc_error_names_the_register() -> None:
    with (
        ModbusServer(ModbusSection(port=0)) as srv,
        pytest.raises(PlcError, match="write 0: exception 2"),
    ):
        run_plc(srv, lambda p: p.write(0, [1]))


def test_register_docs_are_generated_from_the_map() -> None:
    # regenerate: tofcell registers --format md > docs/registers.md (and --format csv)
    assert (DOCS / "registers.md").read_text(encoding="utf-8") == registers_markdown()
    text = (DOCS / "registers.csv").read_text(encoding="utf-8")
    assert text == rm.to_csv()
    codes = (DOCS / "registers_codes.csv").read_text(encoding="utf-8")
    assert codes == rm.to_codes_csv()  # tofcell registers --format codes
    table = list(csv.DictReader(io.StringIO(codes)))
    moved = [r for r in table if r["name"] == "CAMERA_MOVED" and r["table"] == "ResultFlag"]
    assert moved == [
        {**moved[0], "register": "result.flags", "address": "122", "kind": "bit", "bit": "4",
         "value": "16"}
    ]  # fmt: skip
    assert {r["register"] for r in table} == {f"{b}.{f}" for b, f in rm.CODE_TABLES}
    rows = list(csv.DictReader(io.StringIO(text)))
    assert {"name", "address", "count", "type", "unit", "access"} <= set(rows[0])
    by_name = {r["name"]: r for r in rows}
    assert by_name["result_id"]["address"] == "101" and by_name["result_id"]["count"] == "2"
    assert by_name["ack_result_id"]["access"] == "read/write"
    assert (by_name["ack_result_id"]["min"], by_name["ack_result_id"]["max"]) == ("1", "4294967295")
    assert (by_name["yaw_0p1deg"]["min"], by_name["yaw_0p1deg"]["max"]) == ("-899", "900")
    assert (
        by_name["status_bits"]["codes"] == "StatusBit" and by_name["status_bits"]["max"] == "2047"
    )
    assert by_name["float_check"]["type"] == "float32" and by_name["float_check"]["min"] == "1234.5"
    assert by_name["live[7].flags"]["address"] == str(rm.LIVE_SLOT.end - 1)
    assert by_name["idle_timeout_s"]["address"] == str(rm.MAP_END - 1)  # the link block last
    assert len(rows) == sum(len(b.fields) * b.slots for b in rm.BLOCKS)


class SteppingClock:
    """A clock for the image: ``t``, then moving by ``step_s`` after every reading."""

    def __init__(self) -> None:
        self.t, self.step_s = 0.0, 0.0

    def __call__(self) -> float:
        t = self.t
        self.t += self.step_s
        return t


def block_of(img: RegisterImage, b: rm.Block) -> dict[str, int]:
    return rm.decode(b, img.regs[b.base : b.base + b.slot_size], img.order)


def test_camera_ok_and_the_camera_fault_agree_at_the_timeout_boundary() -> None:
    # the clock moves between two readings: at the camera timeout's boundary the
    # status block's CAMERA_OK and the camera block's camera_fault (and the health
    # block's camera_state) must tell the same state of one refresh
    timeout_s = 0.5
    for start in (timeout_s - 0.0015, timeout_s - 0.0005, timeout_s + 0.0005):
        clock = SteppingClock()
        img = RegisterImage(4, camera_timeout_s=timeout_s, clock=clock)
        img.start(model_loaded=True)
        img.add_frame(FrameUpdate(0, 0, 1, 0, 0.0, ()))  # at t = 0
        img.add_status(
            StatusUpdate(
                moved=False, drift_offset_mm=0.0, drift_tilt_deg=0.0, drift_checks=0,
                frames_lost=0, others_ok=True, camera_fault=int(rm.CameraFaultCode.UNPLUGGED),
            )
        )  # fmt: skip
        clock.t, clock.step_s = start, 0.001  # the refresh reads start, then later
        img.refresh()
        ok = bool(block_of(img, rm.STATUS)["status_bits"] & rm.StatusBit.CAMERA_OK)
        fault = block_of(img, rm.CAMERA)["camera_fault"]
        state = block_of(img, rm.HEALTH)["camera_state"]
        assert ok == (start <= timeout_s), start
        assert (fault == 0) == ok, (start, fault)
        assert (state == rm.CameraCode.OPEN) == ok, (start, state)
