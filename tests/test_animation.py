"""formflight.studies.animation: the flight as a video, frame by frame.

The GIF is read back with Pillow: its number of frames is the one the duration, the speed
and the frame rate give, and in its first and last frames each vehicle's marker is where
the log says the vehicle was (the pixel under the axes' transform of the logged x, y has
the vehicle's colour)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from formflight.errors import UserError
from formflight.log import LF
from formflight.scenario import with_overrides
from formflight.studies import animation as an
from formflight.studies.mcap import VEHICLE_COLORS
from formflight.worlds.sim import simulate

SHORT = {"duration_s": 6.0, "settle_s": 1.0}


@pytest.fixture(scope="module")
def run(paper):
    return simulate(with_overrides(paper, SHORT, source="test"), seed=1)


@pytest.fixture
def gif_only(monkeypatch):
    """No ffmpeg here, whatever the machine has: the GIF path, deterministic."""
    monkeypatch.setattr(an, "encoders", lambda: (None, True))


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)], dtype=float)


def test_frames_are_the_duration_times_the_rate_over_the_speed():
    assert an.frame_count(10.0, fps=10, speed=1.0) == 101  # both ends
    assert an.frame_count(10.0, fps=10, speed=4.0) == 26
    assert an.frame_count(10.05, fps=10, speed=4.0) == 26
    t = np.arange(0.0, 36.25 + 1e-9, 0.005)
    times = an.frame_times(t, fps=10, speed=4.0)
    assert len(times) == 91 and times[0] == 0.0 and np.allclose(np.diff(times), 0.4) and times[-1] <= t[-1]


def test_the_writer_is_ffmpeg_when_there_else_pillow_else_one_clear_error(monkeypatch):
    monkeypatch.setattr(an, "encoders", lambda: ("/usr/bin/ffmpeg", True))
    fmt, why = an.choose_writer()
    assert fmt == "mp4" and "ffmpeg is on PATH (/usr/bin/ffmpeg)" in why
    monkeypatch.setattr(an, "encoders", lambda: (None, True))
    fmt, why = an.choose_writer()
    assert fmt == "gif" and "ffmpeg is not on PATH" in why
    monkeypatch.setattr(an, "encoders", lambda: (None, False))
    with pytest.raises(
        UserError, match="no video encoder: ffmpeg is not on PATH and Pillow is not installed"
    ):
        an.choose_writer()


def test_the_gif_has_its_frames_and_shows_the_vehicles_where_they_were(run, tmp_path, gif_only):
    log = run.log
    fps, speed = 4, 8.0
    a = an.animate(log, tmp_path, speed=speed, fps=fps, safety=run.world.sf)
    duration = float(log.t[-1] - log.t[0])
    assert a.path == tmp_path / "flight.gif" and a.frames == an.frame_count(duration, fps, speed)
    gif = Image.open(a.path)
    assert gif.n_frames == a.frames
    assert gif.info["duration"] == 1000 // fps
    frames = an.FlightFrames(log, run.world.sf, speed)  # the same figure: its transforms
    height = int(frames.fig.bbox.height)
    times = an.frame_times(log.t, fps, speed)
    middle = int(np.argmin(abs(times - 0.5 * (log.meta["t_form"] + log.meta["t_land"]))))
    for n in (0, middle, a.frames - 1):  # on the pads, flying the circle, landed
        gif.seek(n)
        img = np.asarray(gif.convert("RGB"), dtype=float)
        assert img.shape[:2] == (height, int(frames.fig.bbox.width))
        i = frames.row_at(float(times[n]))
        for k, name in enumerate(log.names):
            x, y = log.data[i, k, LF["x"]], log.data[i, k, LF["y"]]
            px, py = frames.top.transData.transform((x, y))
            pixel = img[int(round(height - py)), int(round(px))]
            assert np.linalg.norm(pixel - _rgb(VEHICLE_COLORS[k])) < 30, (name, n, pixel)
            # and not just anywhere: a marker's width away, the background
            off = img[int(round(height - py)), int(round(px)) + 12]
            assert np.linalg.norm(off - _rgb(VEHICLE_COLORS[k])) > 60, (name, n, off)


def test_the_artists_show_the_log_at_the_frames_time(run):
    log = run.log
    frames = an.FlightFrames(log, run.world.sf, speed=2.0)
    t_mid = float(log.t[len(log.t) // 2]) + 0.002  # between two log ticks: the earlier one
    frames.update(t_mid)
    i = frames.row_at(t_mid)
    assert log.t[i] <= t_mid < log.t[i + 1]
    for k in range(len(log.names)):
        x, y = frames.markers[k].get_data()
        assert (x[0], y[0]) == (log.data[i, k, LF["x"]], log.data[i, k, LF["y"]])
        rx, ry = frames.refs[k].get_data()
        assert (rx[0], ry[0]) == (log.data[i, k, LF["x_ref"]], log.data[i, k, LF["y_ref"]])
        tz, z = frames.heights[k].get_data()
        assert len(tz) == i + 1 and z[-1] == log.data[i, k, LF["z"]]
        tx, _ = frames.trails[k].get_data()
        assert 0 < len(tx) <= an.TRAIL_S / float(np.median(np.diff(log.t))) + 2
    caption = frames.clock.get_text()
    assert f"t = {t_mid:6.1f} s" in caption and "phase: formation" in caption and "2x real speed" in caption
    rgb = frames.render()
    assert rgb.shape == (int(frames.fig.bbox.height), int(frames.fig.bbox.width), 3)


def test_a_bad_speed_is_refused(run, tmp_path, gif_only):
    for speed in (0.0, -1.0, float("nan")):
        with pytest.raises(UserError, match="--speed = "):
            an.animate(run.log, tmp_path, speed=speed)


def test_one_frame_as_a_png(run, tmp_path):
    path = an.save_frame(run.log, 12.0, tmp_path / "frame.png", run.world.sf)
    with Image.open(path) as im:
        assert im.size == (round(an.FIGSIZE[0] * an.DPI), round(an.FIGSIZE[1] * an.DPI))


def test_a_vehicle_is_red_while_a_rule_holds(run):
    import copy

    from matplotlib.colors import to_hex

    from formflight.studies.mcap import SAFETY_RED

    log = copy.copy(run.log)
    log.data = np.array(run.log.data)
    i = len(log.t) // 2
    log.data[i - 5 : i + 5, 1, LF["x_meas"]] += 3.0  # the follower's mocap out of the arena
    frames = an.FlightFrames(log, run.world.sf)
    frames.update(float(log.t[i]))
    assert to_hex(frames.markers[1].get_color()) == SAFETY_RED
    assert to_hex(frames.markers[0].get_color()) == VEHICLE_COLORS[0]
    assert "safety: follower1: arena" in frames.clock.get_text()
    frames.update(float(log.t[i + 20]))
    assert to_hex(frames.markers[1].get_color()) == VEHICLE_COLORS[1]
