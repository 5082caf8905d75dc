"""PNG figures of ``tofcell evaluate``, drawn with OpenCV (no plotting library)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.coverage import Confusion
from tofcell.hw.errors import ConfigError
from tofcell.hw.files import write_bytes

#: BGR colours for the classes of a plot (cycled)
PALETTE = (
    (180, 119, 31),
    (14, 127, 255),
    (44, 160, 44),
    (40, 39, 214),
    (189, 103, 148),
    (75, 86, 140),
    (194, 119, 227),
    (127, 127, 127),
    (34, 189, 188),
    (207, 190, 23),
)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def confusion_png(
    confusion: dict[str, dict[str, int]], predicted: Sequence[str]
) -> NDArray[np.uint8]:
    """Rows: true classes; columns: what the classifier said (single frames); cells
    shaded by the row share, with the count."""
    rows = list(confusion)
    cols = list(predicted) + sorted({p for r in confusion.values() for p in r} - set(predicted))
    cell, left, top = 64, 170, 120
    img = np.full((top + cell * len(rows) + 20, left + cell * len(cols) + 20, 3), 255, np.uint8)
    cv2.putText(
        img,
        "true class (rows) / reported (columns), single frames",
        (10, 22),
        FONT,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    for j, c in enumerate(cols):
        org = (left + j * cell + 6, top - 8)
        _vertical_text(img, c[:14], org)
    for i, r in enumerate(rows):
        total = max(1, sum(confusion[r].values()))
        cv2.putText(
            img, r[:20], (6, top + i * cell + cell // 2 + 5), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
        for j, c in enumerate(cols):
            n = confusion[r].get(c, 0)
            share = n / total
            shade = int(255 - 200 * share)
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(img, (x0, y0), (x0 + cell - 2, y0 + cell - 2), (255, shade, shade), -1)
            colour = (255, 255, 255) if share > 0.6 else (0, 0, 0)
            cv2.putText(
                img, str(n), (x0 + 6, y0 + cell // 2 + 5), FONT, 0.42, colour, 1, cv2.LINE_AA
            )
    return img


#: the layout of :func:`track_confusion_png` (pixels): a square per count, the row
#: labels' column, the column labels' band, the margin
CELL_PX, LEFT_PX, TOP_PX, MARGIN_PX = 64, 210, 120, 20


def track_confusion_size(n_rows: int, n_cols: int) -> tuple[int, int]:
    """(height, width) of :func:`track_confusion_png` for a matrix of ``n_rows`` true
    classes and ``n_cols`` reported names: one more column (recall) and one more row
    (precision)."""
    return TOP_PX + CELL_PX * (n_rows + 1) + MARGIN_PX, LEFT_PX + CELL_PX * (n_cols + 1) + MARGIN_PX


def track_confusion_png(conf: Confusion) -> NDArray[np.uint8]:
    """The per-track confusion matrix of ``evaluate``: rows the true classes (never
    taught ones marked), columns the reported names (taught classes, unknown, box),
    each count shaded by its share of the row (green on the right answer: the class,
    or unknown or box for a never-taught one; red elsewhere); a last column with the
    row's recall (never taught: the share unknown or box), a last row with each taught
    class's precision."""
    n_r, n_c = len(conf.rows), len(conf.cols)
    h, w = track_confusion_size(n_r, n_c)
    img = np.full((h, w, 3), 255, np.uint8)
    black = (0, 0, 0)
    cv2.putText(
        img,
        "true class (rows) / reported (columns), tracks",
        (10, 22),
        FONT,
        0.5,
        black,
        1,
        cv2.LINE_AA,
    )
    for j, c in enumerate([*conf.cols, "recall"]):
        _vertical_text(img, c[:14], (LEFT_PX + j * CELL_PX + 6, TOP_PX - 8))
    for i, r in enumerate(conf.rows):
        novel = r in conf.novel
        total = int(conf.counts[i].sum())
        y0 = TOP_PX + i * CELL_PX
        label = f"{r[:12]} (untaught)" if novel else r[:22]
        cv2.putText(img, label, (6, y0 + CELL_PX // 2 + 5), FONT, 0.45, black, 1, cv2.LINE_AA)
        right_cols = {"unknown", "box"} if novel else {r}
        for j, c in enumerate(conf.cols):
            n = int(conf.counts[i, j])
            share = n / total if total else 0.0
            fade = int(255 - 200 * share)
            colour = (fade, 255, fade) if c in right_cols else (fade, fade, 255)
            _square(img, i, j, colour, str(n), share > 0.6 and c not in right_cols)
        ok = sum(int(conf.counts[i, conf.cols.index(c)]) for c in right_cols if c in conf.cols)
        _square(img, i, n_c, (235, 235, 235), _short_pct(ok / total if total else float("nan")))
    cv2.putText(
        img,
        "precision",
        (6, TOP_PX + n_r * CELL_PX + CELL_PX // 2 + 5),
        FONT,
        0.45,
        black,
        1,
        cv2.LINE_AA,
    )
    for j, c in enumerate(conf.cols):
        if c not in ("unknown", "box"):
            _square(img, n_r, j, (235, 235, 235), _short_pct(conf.precision(c)))
    return img


def _square(
    img: NDArray[np.uint8],
    i: int,
    j: int,
    colour: tuple[int, int, int],
    text: str,
    white: bool = False,
) -> None:
    x0, y0 = LEFT_PX + j * CELL_PX, TOP_PX + i * CELL_PX
    cv2.rectangle(img, (x0, y0), (x0 + CELL_PX - 2, y0 + CELL_PX - 2), colour, -1)
    ink = (255, 255, 255) if white else (0, 0, 0)
    cv2.putText(img, text, (x0 + 6, y0 + CELL_PX // 2 + 5), FONT, 0.42, ink, 1, cv2.LINE_AA)


def _short_pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.0f}%"


def _vertical_text(img: NDArray[np.uint8], text: str, org: tuple[int, int]) -> None:
    (w, h), _ = cv2.getTextSize(text, FONT, 0.42, 1)
    patch = np.full((h + 6, w + 4, 3), 255, np.uint8)
    cv2.putText(patch, text, (2, h + 2), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    rot = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    x, y = org
    y0 = max(0, y - rot.shape[0])
    img[y0 : y0 + rot.shape[0], x : x + rot.shape[1]] = rot[: y - y0]


def feature_png(
    features: dict[str, list[NDArray[np.float64]]], k: int, title: str, first_index: int
) -> NDArray[np.uint8]:
    """Mean and standard deviation per class of each of the first ``k`` features (for
    the Laplacian eigenvalues the paper's Figure 10), the axis numbered from
    ``first_index`` under ``title``."""
    W, H, left, bottom, top = 760, 420, 60, 40, 30
    img = np.full((H, W + 170, 3), 255, np.uint8)
    stats = {
        n: (np.mean(a, axis=0), np.std(a, axis=0))
        for n, a in ((n, np.stack(f)[:, :k]) for n, f in features.items() if f)
    }
    hi = max([float(np.max(m + s)) for m, s in stats.values()] + [1e-6]) * 1.05

    def xy(i: float, v: float) -> tuple[int, int]:
        return (
            int(left + (W - left - 20) * i / max(1, k - 1)),
            int(H - bottom - (H - bottom - top) * v / hi),
        )

    cv2.line(img, (left, H - bottom), (W - 20, H - bottom), (0, 0, 0), 1)
    cv2.line(img, (left, top), (left, H - bottom), (0, 0, 0), 1)
    for t in np.linspace(0, hi, 5):
        x, y = xy(0, float(t))
        cv2.putText(img, f"{t:.2f}", (6, y + 4), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i in range(k):
        x, _ = xy(i, 0)
        cv2.putText(
            img,
            str(i + first_index),
            (x - 6, H - bottom + 16),
            FONT,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        title,
        (left, 20),
        FONT,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    for c, (name, (m, s)) in enumerate(stats.items()):
        col = PALETTE[c % len(PALETTE)]
        off = (c - len(stats) / 2) * 0.04
        pts = [xy(i + off, float(m[i])) for i in range(k)]
        for a, b in itertools.pairwise(pts):
            cv2.line(img, a, b, col, 1, cv2.LINE_AA)
        for i in range(k):
            x, y0 = xy(i + off, float(m[i] - s[i]))
            _, y1 = xy(i + off, float(m[i] + s[i]))
            cv2.line(img, (x, y0), (x, y1), col, 1)
            cv2.circle(img, pts[i], 2, col, -1)
        cv2.putText(
            img,
            f"{name[:18]} (n={len(features[name])})",
            (W, top + 18 * c + 10),
            FONT,
            0.42,
            col,
            1,
            cv2.LINE_AA,
        )
    return img


def write_png(path: Path, img: NDArray[np.uint8]) -> None:
    """Encode ``img`` as PNG and write it through :mod:`tofcell.hw.files`."""
    try:
        ok, buf = cv2.imencode(".png", img)
    except cv2.error as e:
        raise ConfigError(f"{path}: cannot encode the PNG ({e})") from None
    if not ok:
        raise ConfigError(f"{path}: cannot encode the PNG")
    write_bytes(path, buf.tobytes())
