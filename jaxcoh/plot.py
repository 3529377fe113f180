"""Figures and animations of a run (matplotlib, Agg backend; no display needed).

Every function takes a :class:`jaxcoh.io.RunData` (or a run directory) and writes one
file. 3-D runs are drawn projected on the x-y plane (y up, the gravity axis).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection  # noqa: E402

from jaxcoh import io  # noqa: E402

UM = 1e6  # plot lengths in micrometres when the box is small


def _data(run) -> io.RunData:
    return run if isinstance(run, io.RunData) else io.load_run(run)


def _scale(box) -> tuple[float, str]:
    return (UM, "um") if max(box) < 1e-2 else (1.0, "m")


def _circles(ax, pos, radius, colors, scale, cmap="viridis", norm=None):
    coll = EllipseCollection(2 * radius * scale, 2 * radius * scale,
                             np.zeros_like(radius), units="xy",
                             offsets=pos[:, :2] * scale, offset_transform=ax.transData,
                             cmap=cmap, norm=norm, edgecolors="k", linewidths=0.2)
    coll.set_array(np.asarray(colors, dtype=float))
    ax.add_collection(coll)
    return coll


def _box_axes(ax, box, scale, unit):
    ax.set_xlim(0, box[0] * scale)
    ax.set_ylim(0, box[1] * scale)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")


def trajectories(run, path, max_tracks: int = 200) -> Path:
    """Paths of the particles in the box (x-y), final bodies drawn as discs coloured
    by their number of primary particles."""
    d = _data(run)
    f = d.frames
    box = d.config.box
    s, unit = _scale(box)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    pos = f["position"]
    alive = f["alive"]
    slots = np.nonzero(alive[0])[0][:max_tracks]
    for i in slots:
        live = alive[:, i]
        ax.plot(pos[live, i, 0] * s, pos[live, i, 1] * s, lw=0.6, alpha=0.6)
    last = io.frame_particles(f, -1)
    coll = _circles(ax, last["position"], last["radius"], last["n_primary"], s)
    fig.colorbar(coll, ax=ax, label="primary particles per body")
    _box_axes(ax, box, s, unit)
    ax.set_title(f"trajectories, t = {last['time']:.3g} s")
    return _save(fig, path)


def heights(run, path, max_tracks: int = 100) -> Path:
    """Height (y) of the particles against time, with the mean height."""
    d = _data(run)
    f = d.frames
    s, unit = _scale(d.config.box)
    t = f["time"]
    y = f["position"][:, :, 1]
    alive = f["alive"].astype(bool)
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in np.nonzero(alive[0])[0][:max_tracks]:
        live = alive[:, i]
        ax.plot(t[live], y[live, i] * s, lw=0.6, alpha=0.5)
    mean = np.array([y[k][alive[k]].mean() if alive[k].any() else np.nan
                     for k in range(len(t))])
    ax.plot(t, mean * s, "k", lw=2, label="mean height")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"height y ({unit})")
    ax.set_ylim(0, d.config.box[1] * s)
    ax.legend(loc="upper right")
    ax.set_title("height against time")
    return _save(fig, path)


def velocity_distributions(run, path) -> Path:
    """Histograms of v_x, v_y and |v| at the first and the last frame."""
    d = _data(run)
    f = d.frames
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.5))
    for k, label in ((0, "start"), (-1, "end")):
        p = io.frame_particles(f, k)
        v = p["velocity"]
        for ax, comp, name in ((axes[0], v[:, 0], "v_x"), (axes[1], v[:, 1], "v_y"),
                               (axes[2], np.linalg.norm(v, axis=-1), "|v|")):
            ax.hist(comp, bins=30, alpha=0.55, label=f"{label} (t = {p['time']:.3g} s)")
            ax.set_xlabel(f"{name} (m/s)")
    axes[0].set_ylabel("bodies")
    axes[2].legend(fontsize=8)
    fig.suptitle("velocity distributions")
    return _save(fig, path)


def collisions(run, path) -> Path:
    """Accumulated particle-particle collisions, wall collisions and merges
    (agglomerations) against time."""
    d = _data(run)
    f = d.frames
    t = f["time"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(t, f["collisions"], label="particle-particle collisions")
    ax.plot(t, f["merges"], label="agglomerations (merges)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("accumulated count")
    ax2 = ax.twinx()
    ax2.plot(t, f["wall_collisions"], "C2--", lw=1, label="wall collisions")
    ax2.set_ylabel("accumulated wall collisions")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title("collisions and agglomerations")
    return _save(fig, path)


def size_distribution(run, path) -> Path:
    """Number of bodies with 1, 2, 3... primary particles, at the start and the end."""
    d = _data(run)
    f = d.frames
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, label in ((0, "start"), (-1, "end")):
        p = io.frame_particles(f, k)
        values, counts = np.unique(p["n_primary"], return_counts=True)
        ax.bar(values + (0.2 if k else -0.2), counts, width=0.4,
               label=f"{label} (t = {p['time']:.3g} s)")
    ax.set_yscale("log")
    ax.set_xlabel("primary particles per agglomerate")
    ax.set_ylabel("number of bodies")
    ax.legend()
    ax.set_title("agglomerate size distribution")
    return _save(fig, path)


def animation(run, path, max_frames: int = 60, fps: int = 12, dpi: int = 60) -> Path:
    """A GIF of the run: discs coloured by the number of primary particles of each body.

    The axes, ticks and labels are drawn once; each frame restores that background
    and draws only its discs, the frame and its title (a full redraw per frame, as
    ``FuncAnimation.save`` does, spent ~0.14 s a frame, mostly on tick labels: the
    demo's 51 frames 7.1 s, now 0.7-0.8 s). Frames are written by Pillow, as
    ``PillowWriter`` does.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from PIL import Image

    d = _data(run)
    f = d.frames
    box = d.config.box
    s, unit = _scale(box)
    n = len(f["time"])
    ks = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    top = max(2, int(f["n_primary"].max()))
    norm = Normalize(1, top)
    fig = Figure(figsize=(4.5, 4.5), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _box_axes(ax, box, s, unit)
    title = ax.set_title(" ")
    title.set_animated(True)
    for spine in ax.spines.values():
        spine.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    frames = []
    for k in ks:
        p = io.frame_particles(f, k)
        canvas.restore_region(background)
        coll = _circles(ax, p["position"], p["radius"], p["n_primary"], s, norm=norm)
        coll.set_animated(True)
        title.set_text(f"t = {p['time']:.3g} s, {len(p['radius'])} bodies")
        for artist in (coll, *ax.spines.values(), title):
            ax.draw_artist(artist)
        frames.append(Image.fromarray(np.array(canvas.buffer_rgba())))
        coll.remove()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:],
                   duration=int(1000 / fps), loop=0)
    return path


def all_figures(run, directory, gif: bool = True) -> list[Path]:
    """Every figure (and the GIF) of a run into ``directory``; returns the paths."""
    d = _data(run)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        trajectories(d, out / "trajectories.png"),
        heights(d, out / "height.png"),
        velocity_distributions(d, out / "velocities.png"),
        collisions(d, out / "collisions.png"),
        size_distribution(d, out / "sizes.png"),
    ]
    if d.config.brownian and _equal_start(d):
        from jaxcoh import coagulation

        paths.append(coagulation.figure(d, out / "coagulation.png"))
    if gif:
        paths.append(animation(d, out / "animation.gif"))
    return paths


def _equal_start(d) -> bool:
    """Whether a run starts with equal spheres (the Smoluchowski comparison applies)."""
    alive = np.asarray(d.frames["alive"][0], bool)
    r = np.asarray(d.frames["radius"][0])[alive]
    return bool(r.size) and bool(np.allclose(r, r[0], rtol=1e-9))


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
