"""formflight.studies.plots: each kind of figure is the same PNG, byte for byte, as
``tight_layout`` followed by ``savefig`` gives it (``_save`` skips the extra pass that the
placeholder layout engine ``tight_layout`` leaves would cost)."""

import numpy as np
import pytest

from formflight.studies import plots


def _plain_save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _figures(log, out):
    rng = np.random.default_rng(4)
    f = np.linspace(0.0, 100.0, 257)
    x = np.array([0.5, 1.0, 2.0, 4.0])
    return [
        *plots.paper_figures(log, out),
        plots.bar_chart(
            ["paper", "no damping", "sign switch"],
            {
                "rms [cm]": (np.array([1.1, 2.3, 1.4]), np.array([0.1, 0.2, 0.1])),
                "tv": (rng.random(3), rng.random(3)),
            },
            out / "bars.png",
            "what each idea buys",
        ),
        plots.spectra_plot(
            {"leader": (f, 1e-3 / (1 + f)), "follower1": (f, 1e-2 / (1 + f**2))}, out / "psd.png", "PSD"
        ),
        plots.line_plot(
            x,
            {"rms": (x**0.5, 0.1 * x), "max": (x, 0.2 * x)},
            "latency [ms]",
            "error [m]",
            out / "line.png",
            "t",
        ),
        plots.heat_map(x, x[:3], rng.random((3, 4)), "kp", "kd", "rms [m]", out / "heat.png"),
    ]


def test_every_kind_of_figure_is_the_same_bytes_as_tight_layout_and_savefig(paper_run, tmp_path, monkeypatch):
    log = paper_run[0].log
    ours = _figures(log, tmp_path / "ours")
    monkeypatch.setattr(plots, "_save", _plain_save)
    theirs = _figures(log, tmp_path / "plain")
    assert [p.name for p in ours] == [p.name for p in theirs]
    for a, b in zip(ours, theirs, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


@pytest.mark.parametrize("position", ["true", "meas"])
def test_paper_figures_are_pngs_of_the_sizes_drawn(paper_run, tmp_path, position):
    paths = plots.paper_figures(paper_run[0].log, tmp_path, position)
    sizes = []
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        sizes.append((int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")))
    assert sizes == [(768, 720), (960, 480), (960, 480)]  # 6.4 x 6.0 and 8 x 4 inches at 120 dpi
