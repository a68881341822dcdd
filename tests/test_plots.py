"""The paper's pictures (mmpt_jax.viz: the scene, the views, the series and
the animation) from a short closed-loop run of a K = 4 team padded to six
robot slots and to spare obstacle slots."""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from mmpt_jax.common.atomic import atomic_path
from mmpt_jax.planner import system
from mmpt_jax.planner.params import Dims
from mmpt_jax.sim import rollout, scenario, scenario_arrays
from mmpt_jax.sim.phases import phases
from mmpt_jax.viz import animation, pictures, scene, series, top_view
from mmpt_jax.viz.style import C_PHASE

STEPS = 40
PNGS = ("top_view.png", "iso_view.png", "time_series.png", "robots.png")


@pytest.fixture(scope="module")
def run():
    """A 40-step paper run with 4 of 6 robot slots, 3 of 4 static and 4 of 5
    dynamic obstacle slots real (so every mask has padded entries)."""
    sc = scenario.get_scenario("paper").replace(robots=4, phi_max_effective=None)
    # Short horizons and few solver iterations: a quicker compile, and shapes
    # other than the defaults (H = 6, Hr = 3) for the drawing code.
    dims = Dims(
        k_max=6,
        n_static=4,
        n_dynamic=5,
        horizon=6,
        payload_horizon=3,
        formation_horizon=3,
        dvb_iters=5,
        formation_iters=5,
        roll_iters=5,
    )
    init = scenario_arrays.to_arrays(sc, dims=dims)
    trace = rollout.Runner(chunk=STEPS).run(init, jax.random.key(0), STEPS, records=True)
    geometry = system.make_system(init.params, init.env.robot_mask)
    return trace, init.env, init.params, geometry


def _check_image(path, fmt: str, min_bytes: int):
    assert path.is_file() and path.stat().st_size > min_bytes, path
    with Image.open(path) as im:
        assert im.format == fmt
        assert min(im.size) > 200
        im.verify()


def test_scene_drops_padding(run):
    sc = scene.scene(*run)
    assert sc.K == 4 and sc.x_k.shape == (STEPS, 4, 2) and sc.theta.shape == (STEPS, 4, 6)
    assert sc.static_c.shape == (3, 2) and sc.dyn_p.shape == (STEPS, 4, 2)
    assert sc.u_k.shape == (STEPS, 4, 2) and sc.reg_lo.shape[1] == 4
    assert sc.payload.shape == (STEPS, 8, 3)
    # padded obstacles sit 1 km away: none of them may reach the picture
    assert np.all(np.abs(sc.static_c) < 100) and np.all(np.abs(sc.dyn_p) < 100)
    assert np.all(np.isfinite(sc.shoulder)) and np.all(np.isfinite(sc.wrist))


def test_plot_all_writes_every_file(run, tmp_path):
    out = tmp_path / "pictures"
    files = pictures.plot_all(*run, out, animate=True)
    names = {f.name for f in files}
    assert set(PNGS) | {"animation.gif"} <= names
    for name in PNGS:
        _check_image(out / name, "PNG", 20_000)
    _check_image(out / "animation.gif", "GIF", 20_000)
    with Image.open(out / "animation.gif") as im:
        assert im.n_frames == STEPS
    # the MP4 (imageio-ffmpeg's binary, the test extra installs it): every step,
    # in real time (1/dt frames a second)
    assert "animation.mp4" in names
    info = subprocess.run(
        [animation.ffmpeg_exe(), "-i", str(out / "animation.mp4")], capture_output=True, text=True
    ).stderr
    assert "h264" in info and " 10 fps" in info, info
    duration = re.search(r"Duration: (\d+):(\d+):([\d.]+)", info)
    assert float(duration.group(3)) == pytest.approx(STEPS * 0.1, abs=0.05), info
    # written atomically: nothing is left at a temporary name
    assert sorted(p.name for p in out.iterdir()) == sorted(names)


def test_without_records(run, tmp_path):
    """A trace run with records=False still gives every still picture."""
    trace, env0, params, geometry = run
    bare = dataclasses.replace(trace, record=None)
    files = pictures.plot_all(bare, env0, params, geometry, tmp_path, animate=False)
    assert [f.name for f in files] == list(PNGS)
    for f in files:
        _check_image(f, "PNG", 20_000)


def test_atomic_path_cleans_up(tmp_path):
    target = tmp_path / "x.png"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half a picture")
        raise RuntimeError("renderer died")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path
        tmp.write_bytes(b"ok")
    assert target.read_bytes() == b"ok" and [p.name for p in tmp_path.iterdir()] == ["x.png"]


def test_geometry_helpers():
    r = scene.rectangle((1.0, 2.0), np.pi / 2, 4.0, 2.0)
    assert np.allclose(np.sort(r[:, 0]), [0, 0, 2, 2]) and np.allclose(
        np.sort(r[:, 1]), [0, 0, 4, 4]
    )
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.2, 0.7]])
    hull = scene.convex_hull_2d(pts)
    assert len(hull) == 4
    x, y = hull.T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(1.0)
    wrapped = series.break_wraps(np.array([3.0, 3.1, 3.2, 3.3]))
    assert np.isnan(wrapped).sum() == 1 and np.nanmax(np.abs(wrapped)) <= np.pi


def _x_extent(patch) -> tuple[float, float]:
    xy = patch.get_patch_transform().transform(patch.get_path().vertices)
    return float(xy[:, 0].min()), float(xy[:, 0].max())


def test_phases_and_zoom_are_drawn(run, monkeypatch, tmp_path):
    """On a path through the paper's gate: τ1–τ3 shaded (and labelled on the top
    row) in every panel of the time and robot series; the zoom has d_min circles
    and the overview a snapshot in the gate."""
    trace, env0, params, geometry = run
    sc = scene.scene(*run)
    # the 40-step run stops short of the gate: move its DVB along y = 0 through it
    x_B = np.column_stack([np.linspace(0.0, 30.0, sc.T), np.zeros(sc.T)])
    sc = dataclasses.replace(sc, x_B=x_B)
    want = phases(x_B, sc.static_c, sc.static_r, sc.const["r_max"], sc.const["delta"])
    assert [name for name, _, _ in want] == ["τ1", "τ2", "τ3"]
    assert series.scene_phases(sc) == want
    figs = []
    capture = lambda fig, path: figs.append(fig) or Path(path)
    monkeypatch.setattr(series, "save_figure", capture)
    monkeypatch.setattr(top_view, "save_figure", capture)
    series.time_series(sc, env0, params, geometry, tmp_path / "t.png")
    series.robot_series(sc, env0, params, geometry, tmp_path / "r.png")
    dt = sc.const["dt"]
    for fig, n_axes in zip(figs, (6, 12), strict=True):
        assert len(fig.axes) == n_axes
        for ax in fig.axes:
            spans = {p.get_gid(): _x_extent(p) for p in ax.patches if p.get_gid() in C_PHASE}
            assert spans == {name: pytest.approx((a * dt, b * dt)) for name, a, b in want}
        labels = [
            t.get_text()
            for ax in fig.axes
            for t in ax.texts
            if str(t.get_gid()).startswith("label")
        ]
        assert sorted(labels) == sorted(["τ1", "τ2", "τ3"] * 2)
    robots = figs[1]
    assert any(p.get_gid() == "band" for p in robots.axes[10].patches)  # ±1 rad/s
    assert sum(line.get_gid() == "u_max" for line in robots.axes[2].lines) == 2
    figs.clear()
    top_view.top_view(sc, env0, params, geometry, tmp_path / "v.png", highlight=sc.T - 1)
    zoom = figs[0].axes[1]
    assert sum(p.get_gid() == "d_min" for p in zoom.patches) == 3
    gate = top_view.gate_step(sc)
    assert gate is not None and abs(x_B[gate, 0] - 10.0) < 1.0
    labels = [t.get_text() for t in figs[0].axes[0].texts]
    assert f"{sc.t[gate]:.1f} s (gate)" in labels
