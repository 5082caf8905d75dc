"""ROS 2 bags in MCAP replay like our own recordings: sensor_msgs/msg/Image (16UC1)
and sensor_msgs/msg/CameraInfo in CDR, on the topic names of a ROS 2 ToF driver."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer as Ros2Writer

from tests.conftest import ANY_PORT, NO_LOG
from tofcell.app.cell import RunConfig, run
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.memory import ListSink
from tofcell.hw.recording import RecordingWriter, depth_to_u16_mm
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"
IMAGE = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME
)
CAMERA_INFO = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
    "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
    "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
    "uint32 width\nbool do_rectify\n"
)  # fmt: skip


def test_a_ros2_bag_replays_as_our_own_recording(tmp_path: Path) -> None:
    cell = SimCell(load_scenario(str(SCENARIO)), seed=4)
    frames = [cell.frame(i) for i in range(150)]
    ours, ros = tmp_path / "ours.mcap", tmp_path / "ros2.mcap"
    with RecordingWriter(ours, depth_encoding="16UC1") as w:
        for f in frames:
            w.write(dataclasses.replace(f, amplitude=None))  # the ROS 2 bag has none
    with ros.open("wb") as fh:
        w2 = Ros2Writer(fh)
        img_schema = w2.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        info_schema = w2.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        intr = frames[0].intrinsics
        for f in frames:
            stamp = {"sec": f.device_ns // 1_000_000_000, "nanosec": f.device_ns % 1_000_000_000}
            header = {"stamp": stamp, "frame_id": "tof_optical"}
            if f.counter == frames[0].counter:
                info = {
                    "header": header,
                    "height": intr.height,
                    "width": intr.width,
                    "distortion_model": "plumb_bob",
                    "d": list(intr.distortion),
                    "k": intr.K.ravel().tolist(),
                    "r": np.eye(3).ravel().tolist(),
                    "p": [0.0] * 12,
                    "binning_x": 0,
                    "binning_y": 0,
                    "roi": {
                        "x_offset": 0,
                        "y_offset": 0,
                        "height": 0,
                        "width": 0,
                        "do_rectify": False,
                    },
                }
                w2.write_message("/tof/depth/camera_info", info_schema, info, log_time=f.host_ns)
            mm = depth_to_u16_mm(f.depth_m)
            img = {
                "header": header,
                "height": mm.shape[0],
                "width": mm.shape[1],
                "encoding": "16UC1",
                "is_bigendian": 0,
                "step": mm.shape[1] * 2,
                "data": mm.tobytes(),
            }
            w2.write_message(
                "/tof/depth/image_raw", img_schema, img, log_time=f.host_ns, sequence=f.counter
            )
        w2.finish()

    def results(uri: str) -> list[dict]:
        out = ListSink()
        c = CellConfig(
            camera=CameraSection(uri),
            runner=RunnerConfig(status_every_s=0.0),
            modbus=ANY_PORT,
            log=NO_LOG,
        )
        run(RunConfig(c), [out])
        return [r.to_dict() for r in out.results]

    topics = "depth_topic=/tof/depth/image_raw&info_topic=/tof/depth/camera_info"
    ros_results = results(f"replay://{ros}?{topics}&amplitude_topic=/none")
    assert len(ros_results) >= 2  # the scenario's objects that pass within 150 frames
    assert ros_results == results(f"replay://{ours}")  # the same pixels, the same results
