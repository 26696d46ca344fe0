"""Plots and videos of closed-loop runs (matplotlib, imageio)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hybrid_planner.runners.commonroad import ScenarioRun
    from hybrid_planner.runners.highway import EpisodeResult


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg back end (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lay out ``fig``, write it to ``path`` (PNG; the folder is created) and close it."""
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    pyplot().close(fig)
    return p


def save_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write RGB frames ``(H, W, 3)`` as MP4 (imageio-ffmpeg); as GIF if the suffix is .gif.

    Returns the path written.
    """
    import imageio.v2 as imageio

    p = Path(path)
    if len(frames) == 0:
        raise ValueError("save_video: no frames")
    if p.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"save_video: {p}: the file name must end in .mp4 or .gif")
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".gif":
        # (pillow's GIF writer takes the frame duration in milliseconds)
        imageio.mimsave(p, list[Any](frames), duration=1000.0 / fps, loop=0)
        return p
    # even frame sizes for yuv420p
    h, w = frames[0].shape[:2]
    crop: list[Any] = [f[: h - h % 2, : w - w % 2] for f in frames]
    imageio.mimsave(p, crop, fps=fps, codec="libx264", macro_block_size=1)
    return p


def highway_plot(
    episode: EpisodeResult,
    path: str | Path,
    *,
    log_path: str | Path | None = None,
    baseline: EpisodeResult | None = None,
) -> Path:
    """Speed and cycle time of a highway-env episode (speed from the per-cycle log if given)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    ax = axes[0]
    lp = Path(log_path) if log_path else None
    if lp is not None and lp.is_file():
        recs = [json.loads(line) for line in lp.read_text().splitlines() if line.strip()]
        recs = [r for r in recs if "ego" in r]
        t = [r["t"] for r in recs]
        ax.plot(t, [r["ego"][3] for r in recs], label="ego speed [m/s]")
        ax.plot(t, [r["accel"] for r in recs], label="accel command [m/s^2]", alpha=0.7)
        ax.set_xlabel("t [s]")
        ax.legend()
    ax.set_title(
        f"{episode.env_id} seed {episode.seed}: crashed={episode.crashed}, "
        f"mean speed {episode.mean_speed:.1f} m/s"
    )
    ax2 = axes[1]
    ax2.hist(episode.cycle_ms, bins=30, alpha=0.8, label="hybrid-planner")
    if baseline is not None and baseline.cycle_ms:
        ax2.hist(baseline.cycle_ms, bins=30, alpha=0.6, label="IDM/MOBIL")
    ax2.set_xlabel("cycle wall time [ms]")
    ax2.legend()
    return save_figure(fig, path)


def _draw_map(ax: Any, run: ScenarioRun) -> None:
    world = run.world
    if world is None:
        return
    for lane in world.lanes.values():
        poly = np.concatenate((lane.left, lane.right[::-1]))
        ax.fill(poly[:, 0], poly[:, 1], color="0.9", ec="0.7", lw=0.4, zorder=0)
    for g in world.goal.polygons:
        ax.fill(g[:, 0], g[:, 1], color="tab:green", alpha=0.3, zorder=1, label="goal")


def commonroad_plot(run: ScenarioRun, path: str | Path) -> Path:
    """Map, goal, executed ego path and speed profile of a CommonRoad closed-loop run.

    Raises:
        ValueError: before anything is drawn or written, if ``run.ks_centre`` is not ``(N, 5)``
            with N >= 1, if any executed state is non-finite (a broken run is reported, not
            drawn with holes), or if ``run.inputs`` is not ``(N-1, 2)``.
    """
    ks = np.asarray(run.ks_centre, dtype=np.float64)
    if ks.ndim != 2 or ks.shape[1] != 5 or ks.shape[0] == 0:
        raise ValueError(
            f"commonroad_plot: run.ks_centre: expected (N, 5) with at least one state, "
            f"got {ks.shape}"
        )
    bad = np.flatnonzero(~np.all(np.isfinite(ks), axis=1))
    if bad.size:
        raise ValueError(
            f"commonroad_plot: run.ks_centre: non-finite state at row(s) {bad[:10].tolist()}"
            f"{' ...' if bad.size > 10 else ''} of {ks.shape[0]}"
        )
    inputs = np.asarray(run.inputs, dtype=np.float64)
    if inputs.shape != (ks.shape[0] - 1, 2):
        raise ValueError(
            f"commonroad_plot: run.inputs: expected {(ks.shape[0] - 1, 2)} (one per step), "
            f"got {inputs.shape}"
        )
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [2, 1]})
    ax = axes[0]
    _draw_map(ax, run)
    xy = run.ks_centre[:, :2]
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=2, label="ego (executed)")
    ax.plot(xy[0, 0], xy[0, 1], "o", color="tab:blue")
    pad = 40.0
    ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    m = run.metrics
    ax.set_title(
        f"{m['scenario']} ({m['prediction']}): success={m['success']} "
        f"collision={m['collision']} offroad={m['offroad']}"
    )
    ax.legend(loc="best", fontsize=8)
    t = np.arange(run.ks_centre.shape[0]) * m["dt"]
    axes[1].plot(t, run.ks_centre[:, 3], label="v [m/s]")
    if run.inputs.shape[0]:
        axes[1].step(t[:-1], run.inputs[:, 0], where="post", label="a [m/s^2]")
    axes[1].set_xlabel("t [s]")
    axes[1].legend()
    return save_figure(fig, path)


def commonroad_video(
    run: ScenarioRun, path: str | Path, fps: int = 5, ego_size: tuple[float, float] | None = None
) -> Path:
    """Animation of a CommonRoad run: agents at each step, candidates and the chosen plan.

    ``ego_size``: (length, width) [m] of the ego's box; default the default vehicle's
    (:class:`~solvers.dynamics.VehicleParams`, BMW 320i).
    """
    from solvers.dynamics import VehicleParams

    length, width = (
        ego_size
        if ego_size is not None
        else (
            VehicleParams().length,
            VehicleParams().width,
        )
    )
    plt = pyplot()
    world = run.world
    frames = []
    for i, result in enumerate(run.results):
        fig, ax = plt.subplots(figsize=(8, 6))
        _draw_map(ax, run)
        k = (world.initial_time_step if world is not None else 0) + i
        if world is not None:
            ag = world.agents_at(k)
            for b in ag.boxes:
                _box(ax, b, "tab:red")
        st = result.candidates.states
        for c in st:
            ax.plot(c[:, 0], c[:, 1], color="0.5", lw=0.5)
        tr = result.trajectory.states
        ax.plot(tr[:, 0], tr[:, 1], color="tab:blue", lw=2)
        e = run.ks_centre[i]
        _box(ax, np.array([e[0], e[1], e[2], length, width]), "tab:blue")
        ax.set_xlim(e[0] - 50, e[0] + 50)
        ax.set_ylim(e[1] - 37, e[1] + 37)
        ax.set_aspect("equal")
        ax.set_title(f"step {k}  v={e[3]:.1f} m/s  {result.switch_reason}")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    return save_video(frames, path, fps=fps)


def _box(ax: Any, b: np.ndarray, color: str) -> None:
    c, s = np.cos(b[2]), np.sin(b[2])
    hl, hw = b[3] / 2, b[4] / 2
    pts = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw], [hl, hw]])
    rot = pts @ np.array([[c, s], [-s, c]])
    ax.fill(rot[:, 0] + b[0], rot[:, 1] + b[1], color=color, alpha=0.6)
