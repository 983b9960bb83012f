"""The flight as an animation (issue 29): ``flight.mp4`` or ``flight.gif``.

Each frame (matplotlib, Agg canvas, no pyplot) shows the top view (x-y [m; world frame]:
arena, geofence, each vehicle, its reference, its trail over the last :data:`TRAIL_S`
seconds and the formation's leader-follower links) and the height (z [m] against t [s]
up to the frame's time, with the references), the time and the phase. A vehicle is drawn
red while one of the safety rules holds for it (:func:`formflight.studies.mcap.safety_bits`).

Frames are :data:`FPS` a second of the video; at ``speed`` 1 they are 1 / FPS seconds of
the run apart (real speed), at ``speed`` X they are X / FPS apart (X times faster). The
video is an MP4 through matplotlib's ``FFMpegWriter`` when ``ffmpeg`` is on PATH, else a
GIF through Pillow (:class:`GifWriter`, a palette per frame to keep it small).
"""

from __future__ import annotations

import importlib.util
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.animation import AbstractMovieWriter, FFMpegWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..errors import UserError
from ..ground.mission import PHASE_NAMES
from ..ground.safety import SF
from ..log import LF, FlightLog
from .mcap import SAFETY_RED, VEHICLE_COLORS, default_safety_row, positions, rule_names, safety_bits

#: frames per second of the video
FPS = 10
#: the frame: size [inches] at DPI dots per inch (768 x 336 pixels)
FIGSIZE = (9.6, 4.2)
DPI = 80
#: each vehicle's trail in the top view [s]
TRAIL_S = 10.0
#: colours of a GIF frame's palette
GIF_COLORS = 64


def frame_count(duration_s: float, fps: float = FPS, speed: float = 1.0) -> int:
    """Frames of an animation of a run ``duration_s`` long [s]: one every ``speed / fps``
    seconds of the run, from its start, up to its end (both ends included when they fall
    on a frame): ``floor(duration_s * fps / speed) + 1``."""
    return math.floor(duration_s * fps / speed + 1e-9) + 1


def frame_times(t: np.ndarray, fps: float = FPS, speed: float = 1.0) -> np.ndarray:
    """The run times [s] of the frames of a log with times ``t`` (T,) [s]."""
    n = frame_count(float(t[-1] - t[0]), fps, speed)
    return float(t[0]) + np.arange(n) * (speed / fps)


def encoders() -> tuple[str | None, bool]:
    """What can encode here: (the path of ``ffmpeg`` on PATH or None, whether Pillow is
    installed)."""
    return shutil.which("ffmpeg"), importlib.util.find_spec("PIL") is not None


def choose_writer() -> tuple[str, str]:
    """The video format (``"mp4"`` or ``"gif"``) and why (a sentence for the user).

    Raises:
        UserError: neither ffmpeg nor Pillow is available."""
    ffmpeg, pillow = encoders()
    if ffmpeg:
        return "mp4", f"ffmpeg is on PATH ({ffmpeg}): an MP4 through matplotlib's FFMpegWriter"
    if pillow:
        return "gif", "ffmpeg is not on PATH: a GIF through Pillow (with ffmpeg it would be a smaller MP4)"
    raise UserError(
        "--animate: no video encoder: ffmpeg is not on PATH and Pillow is not installed "
        "(install ffmpeg, or pip install pillow)"
    )


class GifWriter(AbstractMovieWriter):
    """matplotlib's movie-writer interface for a GIF through Pillow, written as it goes. A
    frame is what the figure's Agg canvas holds (:meth:`FlightFrames.render` drew it): the
    rectangle that changed since the last frame, in a palette of its own of
    :data:`GIF_COLORS` - 1 colours, with the pixels that did not change transparent (as
    Pillow's own GIF writer optimises), appended to the file through Pillow's
    ``GifImagePlugin.getheader`` and ``getdata``. Memory: one frame. (matplotlib's
    ``PillowWriter``, and Pillow's ``save_all``, keep every frame until the end: 0.5 GB for
    a paper run at real speed.)"""

    def setup(self, fig: Figure, outfile: str | Path, dpi: float | None = None) -> None:
        """Open ``outfile`` for the frames of ``fig`` (matplotlib's writer interface)."""
        super().setup(fig, outfile, dpi=dpi)
        self._fh = open(outfile, "wb")  # noqa: SIM115  (closed by finish, as matplotlib's writers do)
        self._last: np.ndarray | None = None

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        """Append the canvas as the next frame (``savefig_kwargs``: ignored, the canvas is
        drawn already)."""
        from PIL import GifImagePlugin

        rgb = _rgb(self.fig)
        if self._last is None:
            box = (0, 0, rgb.shape[1], rgb.shape[0])
            changed = np.ones(rgb.shape[:2], dtype=bool)
        else:
            changed = (rgb != self._last).any(axis=2)
            rows, cols = np.flatnonzero(changed.any(axis=1)), np.flatnonzero(changed.any(axis=0))
            box = (
                (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
                if len(rows)
                else (0, 0, 1, 1)
            )
        x0, y0, x1, y1 = box
        frame = _palette_frame(rgb[y0:y1, x0:x1], changed[y0:y1, x0:x1])
        if self._last is None:
            header, _ = GifImagePlugin.getheader(frame, info={"loop": 0, "duration": 1})
            self._fh.write(b"".join(header))
        data = GifImagePlugin.getdata(
            frame,
            offset=(x0, y0),
            duration=1000 / self.fps,
            include_color_table=True,
            transparency=GIF_COLORS - 1,
            disposal=1,  # keep the frame: the next one draws over it
        )
        self._fh.write(b"".join(data))
        self._last = rgb

    def finish(self) -> None:
        """End the file (its trailer) and close it."""
        self._fh.write(b";")  # the GIF trailer
        self._fh.close()


def _palette_frame(rgb: np.ndarray, changed: np.ndarray) -> Any:
    """A palette image (Pillow, mode P) of ``rgb`` (h, w, 3) uint8: its colours reduced to
    GIF_COLORS - 1, and index GIF_COLORS - 1 (the transparent one) where not ``changed``."""
    from PIL import Image

    q = Image.fromarray(np.ascontiguousarray(rgb)).quantize(
        GIF_COLORS - 1, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
    )
    idx = np.array(q, dtype=np.uint8)
    idx[~changed] = GIF_COLORS - 1
    palette = (q.getpalette() or [])[: 3 * (GIF_COLORS - 1)]
    palette += [0] * (3 * GIF_COLORS - len(palette))
    frame = Image.frombytes("P", (idx.shape[1], idx.shape[0]), idx.tobytes())
    frame.putpalette(palette)
    return frame


class CanvasFFMpegWriter(FFMpegWriter):
    """matplotlib's ``FFMpegWriter``, fed what the figure's Agg canvas holds
    (:meth:`FlightFrames.render` drew it) instead of drawing the figure once more."""

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        """Send the canvas to ffmpeg as the next frame."""
        canvas = self.fig.canvas
        assert isinstance(canvas, FigureCanvasAgg)
        # the pipe to ffmpeg that MovieWriter.setup started (frame_format: rgba, the canvas's)
        self._proc.stdin.write(bytes(canvas.buffer_rgba()))  # type: ignore[attr-defined]


def _rgb(fig: Figure) -> np.ndarray:
    """What the figure's Agg canvas holds, (H, W, 3) uint8 (row 0 at the top)."""
    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    return np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])


class FlightFrames:
    """The figure of an animation and its artists; :meth:`update` moves them to a time.

    Attributes (per vehicle k, in the log's order): ``markers[k]`` (its position in the top
    view, x-y [m]), ``refs[k]`` (its reference), ``trails[k]``, ``heights[k]`` (z(t) so far),
    ``height_refs[k]``, ``height_markers[k]``; ``links`` (leader-follower lines), ``clock``
    (the time and phase text). ``fig``, ``top`` and ``side`` are the figure and its two axes.
    """

    def __init__(self, log: FlightLog, safety: np.ndarray | None = None, speed: float = 1.0) -> None:
        self.log = log
        self.speed = speed
        self.pos = positions(log)
        self.ref = log.data[:, :, LF["x_ref"] : LF["z_ref"] + 1]
        sf = default_safety_row(log.meta) if safety is None else np.asarray(safety, dtype=float)
        self.bits = safety_bits(log, sf)
        self.fig = Figure(figsize=FIGSIZE, dpi=DPI)
        FigureCanvasAgg(self.fig)
        self.top, self.side = self.fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.35]})
        self._draw_arena(sf)
        self._draw_side()
        n = len(log.names)
        colors = [VEHICLE_COLORS[k % len(VEHICLE_COLORS)] for k in range(n)]
        top, side = self.top.plot, self.side.plot  # every moving artist is animated: drawn by render
        self.links = [top([], [], "-", color="0.65", lw=1.0, animated=True)[0] for _ in range(n - 1)]
        self.trails = [top([], [], "-", color=c, lw=1.2, alpha=0.6, animated=True)[0] for c in colors]
        self.refs = [top([], [], "x", color=c, ms=7, mew=1.5, animated=True)[0] for c in colors]
        self.markers = [
            top([], [], "o", color=c, ms=9, mec="k", mew=0.8, label=name, animated=True)[0]
            for c, name in zip(colors, log.names, strict=True)
        ]
        self.heights = [side([], [], "-", color=c, lw=1.2, animated=True)[0] for c in colors]
        self.height_refs = [side([], [], ":", color=c, lw=1.2, animated=True)[0] for c in colors]
        self.height_markers = [
            side([], [], "o", color=c, ms=6, mec="k", mew=0.6, animated=True)[0] for c in colors
        ]
        self.now = self.side.axvline(float(log.t[0]), color="0.7", lw=0.8, animated=True)
        self.top.legend(loc="upper right", fontsize=7, markerscale=0.7)
        self.clock = self.fig.text(0.01, 0.985, "", ha="left", va="top", fontsize=10, family="monospace")
        self.clock.set_animated(True)
        self.fig.subplots_adjust(left=0.07, right=0.98, bottom=0.13, top=0.86, wspace=0.22)
        self._background: Any = None

    def _draw_arena(self, sf: np.ndarray) -> None:
        """The top view's fixed part: arena (grey) and geofence (orange, dashed) [m]."""
        a, f = sf[SF.span("ARENA")], sf[SF.span("FENCE")]
        for box, style in (
            (a, {"color": "0.55", "lw": 1.0}),
            (f, {"color": "#ff9900", "lw": 0.9, "ls": "--"}),
        ):
            self.top.plot(
                [box[0], box[1], box[1], box[0], box[0]], [box[2], box[2], box[3], box[3], box[2]], **style
            )
        pad = 0.2
        self.top.set_xlim(a[0] - pad, a[1] + pad)
        self.top.set_ylim(a[2] - pad, a[3] + pad)
        self.top.set_aspect("equal")
        self.top.set_xlabel("x [m]")
        self.top.set_ylabel("y [m]")
        self.top.set_title("top view", fontsize=9)
        self.top.grid(True, alpha=0.3)

    def _draw_side(self) -> None:
        """The height plot's axes: the whole run's time, the arena's height."""
        t = self.log.t
        ztop = float(np.nanmax(np.r_[self.pos[..., 2].ravel(), self.ref[..., 2].ravel(), 0.5]))
        self.side.set_xlim(float(t[0]), float(t[-1]))
        self.side.set_ylim(-0.05, 1.15 * ztop)
        self.side.set_xlabel("t [s]")
        self.side.set_ylabel("z [m]")
        self.side.set_title("height (dotted: reference)", fontsize=9)
        self.side.grid(True, alpha=0.3)

    def row_at(self, t: float) -> int:
        """The log row a frame at run time ``t`` [s] shows: the last at or before ``t``."""
        return max(0, int(np.searchsorted(self.log.t, t + 1e-9, side="right")) - 1)

    def update(self, t: float) -> None:
        """Move every artist to run time ``t`` [s]."""
        i = self.row_at(t)
        lo = int(np.searchsorted(self.log.t, self.log.t[i] - TRAIL_S))
        for k in range(len(self.log.names)):
            p = self.pos[: i + 1, k]
            self.trails[k].set_data(p[lo:, 0], p[lo:, 1])
            self.refs[k].set_data([self.ref[i, k, 0]], [self.ref[i, k, 1]])
            self.markers[k].set_data([p[i, 0]], [p[i, 1]])
            unsafe = bool(self.bits[i, k])
            self.markers[k].set_color(SAFETY_RED if unsafe else VEHICLE_COLORS[k % len(VEHICLE_COLORS)])
            self.markers[k].set_markeredgecolor("k")
            self.heights[k].set_data(self.log.t[: i + 1], p[:, 2])
            self.height_refs[k].set_data(self.log.t[: i + 1], self.ref[: i + 1, k, 2])
            self.height_markers[k].set_data([self.log.t[i]], [p[i, 2]])
        for k, line in enumerate(self.links, start=1):
            line.set_data([self.pos[i, 0, 0], self.pos[i, k, 0]], [self.pos[i, 0, 1], self.pos[i, k, 1]])
        self.now.set_xdata([self.log.t[i], self.log.t[i]])
        self.clock.set_text(self._caption(t, i))

    def moving(self) -> list[Any]:
        """The artists :meth:`update` moves, in drawing order (bottom first)."""
        return [
            *self.links,
            *self.trails,
            *self.refs,
            *self.markers,
            self.now,
            *self.heights,
            *self.height_refs,
            *self.height_markers,
            self.clock,
        ]

    def render(self) -> np.ndarray:
        """Draw the frame on the figure's canvas: the fixed part (axes, arena, labels) is
        drawn once and copied back each frame (blitting: its ticks and labels were 60 % of
        a frame's time), then the moving artists; return the frame, (H, W, 3) uint8."""
        canvas = self.fig.canvas
        assert isinstance(canvas, FigureCanvasAgg)
        if self._background is None:
            canvas.draw()  # everything but the animated artists
            self._background = canvas.copy_from_bbox(self.fig.bbox)
        canvas.restore_region(self._background)
        for artist in self.moving():
            self.fig.draw_artist(artist)
        return _rgb(self.fig)

    def _caption(self, t: float, i: int) -> str:
        """The time, the phase (the leader's; others named where they differ), the rules
        that hold, and the speed."""
        names = self.log.names
        ph = [int(v) for v in self.log.data[i, :, LF["phase"]]]
        label = [PHASE_NAMES[p] if 0 <= p < len(PHASE_NAMES) else str(p) for p in ph]
        text = f"t = {t:6.1f} s   phase: {label[0]}"
        others = [f"{n} {lab}" for n, lab in zip(names[1:], label[1:], strict=True) if lab != label[0]]
        if others:
            text += f" ({', '.join(others)})"
        unsafe = [
            f"{n}: {', '.join(rule_names(int(self.bits[i, k])))}"
            for k, n in enumerate(names)
            if self.bits[i, k]
        ]
        if unsafe:
            text += "   safety: " + "; ".join(unsafe)
        speed = "real speed" if self.speed == 1 else f"{self.speed:g}x real speed"
        return text + f"   [{speed}]"


@dataclass
class Animation:
    """A written animation: its file, its number of frames, its format and why."""

    path: Path
    frames: int
    fps: int
    speed: float
    reason: str


def animate(
    log: FlightLog,
    out_dir: Path,
    *,
    speed: float = 1.0,
    fps: int = FPS,
    safety: np.ndarray | None = None,
) -> Animation:
    """Write ``flight.mp4`` (ffmpeg on PATH) or ``flight.gif`` into ``out_dir``: the whole
    log, one frame every ``speed / fps`` seconds of it, played at ``fps`` frames a second
    (``speed`` times real speed). ``safety``: the run's (SF.SIZE,) thresholds
    (:func:`formflight.studies.mcap.write_mcap`).

    Raises:
        UserError: ``speed`` is not a positive number, or no encoder is available."""
    if not (speed > 0 and math.isfinite(speed)):
        raise UserError(f"--speed = {speed}: must be a number > 0 (1: real speed, 4: four times faster)")
    fmt, reason = choose_writer()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"flight.{fmt}"
    frames = FlightFrames(log, safety, speed)
    times = frame_times(log.t, fps, speed)
    writer: AbstractMovieWriter = CanvasFFMpegWriter(fps=fps) if fmt == "mp4" else GifWriter(fps=fps)
    with writer.saving(frames.fig, str(path), DPI):
        for t in times:
            frames.update(float(t))
            frames.render()
            writer.grab_frame()
    return Animation(path, len(times), fps, speed, reason)


def save_frame(log: FlightLog, t: float, path: Path, safety: np.ndarray | None = None) -> Path:
    """One frame of the animation, at run time ``t`` [s], as a PNG at ``path``."""
    from PIL import Image

    frames = FlightFrames(log, safety)
    frames.update(t)
    Image.fromarray(frames.render()).save(path)
    return path
