"""``sim://SCENARIO?seed=N&realtime=0|1&frames=N&endless=0|1&kinds=A,B&count=N`` — the
simulated cell as a camera.

``SCENARIO`` is a shipped scenario name or a path to a TOML file. ``realtime=1``
paces frames at the scenario's fps and, like a real camera, drops the frames a
slow reader missed (the counter then skips); the default ``0`` renders every frame
as fast as asked (tests, recordings). ``frames`` limits the stream (default: the
scenario's ``duration_s``; ``frames=0`` streams forever). ``endless=1``: no end, and
the scenario's random stream goes on without end (the same seed, the same stream;
the default for ``tofcell run`` when the URI gives neither ``frames`` nor
``endless``: :meth:`SimCamera.stream_until_stopped`). Timestamps are synthetic
and deterministic: ``device_ns = i * 1e9 / fps`` and ``host_ns = EPOCH_NS +
device_ns``, so the same URI always produces the same bytes. ``kinds`` and ``count``
replace the kinds and the number of objects of the scenario's random stream (for
example ``sim://tools?kinds=helmet&count=8``: a run of helmets to teach the
classifier).

The empty belt at the start is measured in frames delivered, not in seconds: in
real time, while the scene still shows the empty belt, frames a slow reader missed
(a process compiling or calibrating on a busy machine) do not advance the scene,
so the first ``empty_s * fps`` frames delivered show the empty belt however slow the
reader is (their counters still skip: the frames passed). After that the scene
follows the clock. The scene time of frame ``counter`` is then ``(counter - shift)
/ fps`` with :attr:`SimCamera.scene_shift` (0 when nothing waited).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

from tofcell.hw.camera import Camera, bool_param, check_params, int_param
from tofcell.hw.errors import ConfigError, EndOfStream
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import MAX_SEED, SimCell
from tofcell.hw.sim.scenario import Scenario, load_scenario, validate

#: the URI parameters of ``sim://``
PARAMS = ("seed", "realtime", "frames", "endless", "kinds", "count")


def _restream(s: Scenario, params: dict[str, str], uri: str) -> Scenario:
    r = s.stream.random
    if r is None:
        raise ConfigError(
            f"camera URI {uri!r}: kinds/count need a scenario with a random stream "
            f"({s.name} has none)"
        )
    kinds = tuple(k.strip() for k in params.get("kinds", ",".join(r.kinds)).split(",") if k.strip())
    if not kinds:
        raise ConfigError(f"camera URI {uri!r}: parameter kinds names no shape")
    r = dataclasses.replace(
        r, kinds=kinds, count=int_param(params, "count", r.count, uri, minimum=0)
    )
    out = dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=r))
    try:
        validate(out)
    except ConfigError as e:
        raise ConfigError(f"camera URI {uri!r}: {e}") from None
    return out


class SimCamera(Camera):
    """A camera whose frames are rendered by :class:`SimCell`."""

    def __init__(
        self,
        uri: str,
        scenario: Scenario,
        seed: int = 0,
        realtime: bool = False,
        frames: int | None = None,
        endless: bool | None = None,
    ) -> None:
        super().__init__(uri)
        self.scenario = scenario
        self.seed = seed
        self.realtime = realtime
        #: no end, the random stream continued (None: not said; False: the scenario's)
        self.endless = endless
        self._frames = frames
        self.n_frames = 0 if endless else scenario.n_frames if frames is None else frames
        self.cell: SimCell | None = None
        self._index = 0
        self._t0 = 0.0
        #: frames of the empty belt at the start (measured in frames delivered)
        self._empty_frames = 0
        #: counter - scene index (real time: frames missed while the belt was empty)
        self.scene_shift = 0
        self._scene = -1

    @classmethod
    def from_uri(cls, uri: str, target: str, params: dict[str, str]) -> SimCamera:
        check_params(params, PARAMS, uri)
        scenario = load_scenario(target or "default")
        if "kinds" in params or "count" in params:
            scenario = _restream(scenario, params, uri)
        frames = params.get("frames")
        if frames is not None and bool_param(params, "endless", False, uri):
            raise ConfigError(f"camera URI {uri!r}: frames and endless=1 exclude each other")
        return cls(
            uri,
            scenario,
            seed=int_param(params, "seed", 0, uri, minimum=0, maximum=MAX_SEED),
            realtime=bool_param(params, "realtime", False, uri),
            frames=None if frames is None else int_param(params, "frames", 0, uri, minimum=0),
            endless=bool_param(params, "endless", False, uri) if "endless" in params else None,
        )

    @property
    def paced(self) -> bool:
        return self.realtime

    def stream_until_stopped(self) -> None:
        """The main job's camera: unless the URI says ``frames`` or ``endless``, a
        scenario with a random stream runs without end (its stream continued); one
        of explicit objects only (a scripted scene) keeps its duration."""
        if self.endless is None and self._frames is None and self.scenario.stream.random:
            self.endless = True
            self.n_frames = 0
            self.cell = None  # made again, endless, at the open

    def _open_internal(self) -> None:
        if self.cell is None:
            self.cell = SimCell(self.scenario, self.seed, endless=bool(self.endless))
        self._index = 0
        self._t0 = time.monotonic()
        t_empty_s = max(0.0, self.cell.empty_until_s())  # inf: the belt stays empty
        fps = self.scenario.fps
        self._empty_frames = math.floor(t_empty_s * fps) if math.isfinite(t_empty_s) else 2**62
        self.scene_shift = 0
        self._scene = -1

    def _close_internal(self) -> None:
        pass

    def _stream_first_counter(self) -> int | None:
        return 0  # the counter is the frame index, from the open (realtime: its clock)

    def _grab_internal(self, timeout_s: float) -> Frame:
        assert self.cell is not None
        i = self._index
        if self.realtime:
            behind = int((time.monotonic() - self._t0) * self.scenario.fps)
            i = max(i, behind)  # frames nobody grabbed in time are gone
        if self.n_frames and i >= self.n_frames:
            raise EndOfStream(f"{self.uri}: end of scenario after {i} frames")
        if self.realtime:
            delay = self._t0 + i / self.scenario.fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self._index = i + 1
        scene = i - self.scene_shift
        if self._scene + 1 < self._empty_frames and scene > self._scene + 1:
            scene = self._scene + 1  # the empty belt waits for a slow reader
            self.scene_shift = i - scene
        self._scene = scene
        return self.cell.frame(i, scene)

    def ground_truth(self) -> dict[str, Any]:
        """JSON-ready ground truth of the whole run (see :meth:`SimCell.ground_truth`;
        an endless stream: the objects generated so far)."""
        if self.cell is None:
            self.cell = SimCell(self.scenario, self.seed, endless=bool(self.endless))
        return self.cell.ground_truth()
