"""``tofcell devices``' V4L2 part: the ``/dev/video*`` capture nodes whose formats a
shipped generic profile fits (its depth format offered), each with the ``v4l2://`` URI
that opens it; the amplitude node of the same camera (same ``bus_info``, the profile's
amplitude format) is named in the URI. Matched by format only (frame sizes are not
enumerated: VIDIOC_ENUM_FRAMESIZES is not built), by the generic profiles only (V4L2
does not tell the VID:PID).
"""

from __future__ import annotations

import errno
import re
from dataclasses import dataclass
from pathlib import Path

from tofcell.hw.uvc.profile import GENERIC, load_profile, shipped_profiles
from tofcell.hw.v4l2 import ioctl as v
from tofcell.hw.v4l2.backend import permission_hint, pixel_format


@dataclass(frozen=True)
class NodeInfo:
    path: str
    card: str
    bus_info: str
    capture: bool
    formats: tuple[str, ...]


def video_nodes(dev: Path = Path("/dev")) -> list[str]:
    """The ``/dev/videoN`` paths, by N."""
    found = [p for p in dev.glob("video*") if re.fullmatch(r"video\d+", p.name)]
    return [str(p) for p in sorted(found, key=lambda p: int(p.name[5:]))]


def probe(io: v.Io, path: str) -> NodeInfo:
    """What a node is (QUERYCAP, ENUM_FMT). Raises OSError."""
    fd = io.open(path)
    try:
        node = v.query_node(io, fd, path)
    finally:
        io.close(fd)
    return NodeInfo(path, node.card, node.bus_info, node.capture, node.formats)


def node_lines(io: v.Io, paths: list[str], all_nodes: bool = False) -> list[str]:
    """One line per depth node a generic profile fits (``all_nodes``: every node)."""
    profiles = [load_profile(n) for n in shipped_profiles()]
    generic = [p for p in profiles if p.vendor_id == 0]
    infos: list[NodeInfo] = []
    lines: list[str] = []
    for path in paths:
        try:
            infos.append(probe(io, path))
        except OSError as e:
            if all_nodes or e.errno in (errno.EACCES, errno.EPERM):
                hint = (
                    f" ({permission_hint(path)})" if e.errno in (errno.EACCES, errno.EPERM) else ""
                )
                lines.append(f"{path}: cannot read it: {e.strerror or e}{hint}")
    for n in infos:
        fits = [
            p
            for p in generic
            if p.depth_format and n.capture and pixel_format(p.depth_format) in n.formats
        ]
        if fits:
            p = fits[0]
            amp = ""
            if p.amplitude_format:
                want = pixel_format(p.amplitude_format)
                partner = next(
                    (
                        m
                        for m in infos
                        if m is not n
                        and m.capture
                        and m.bus_info == n.bus_info
                        and want in m.formats
                    ),
                    None,
                )
                amp = f"amplitude={partner.path}" if partner else ""
            query = "&".join(
                x for x in (amp, "" if p.name == GENERIC else f"profile={p.name}") if x
            )
            lines.append(
                f"v4l2://{n.path}{'?' + query if query else ''}  {n.card}  "
                f"({n.bus_info}, {p.name}, formats {' '.join(f.strip() for f in n.formats)})"
            )
        elif all_nodes:
            what = (
                "formats " + " ".join(f.strip() for f in n.formats) if n.capture else "no capture"
            )
            lines.append(f"{n.path}  {n.card}  ({n.bus_info}, {what}, no profile)")
    return lines
