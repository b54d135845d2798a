"""Side-by-side videos of policies on the paper scenarios (``wmr-benchmark --video``).

The env's renderer draws one env's frame as the env steps; a video of several policies side by side is drawn
from the recorded trajectories instead, with matplotlib blitting on the Agg canvas: the reference path, the axes and the
labels are drawn once; each frame restores that background and draws only the moving artists (the robot, its
trail, the reference point, the clock), then hands the pixels to ffmpeg (``imageio-ffmpeg``'s bundled binary).
One panel per policy, all on the same episode and clock.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from baselines.rollout import Trajectory

#: Sim seconds per video second, and frames per video second.
DEFAULT_SPEED = 4.0
DEFAULT_FPS = 25


def _robot_outline(x: float, y: float, theta: float, size: float) -> np.ndarray:
    """A triangle pointing along ``theta``, centred at ``(x, y)``."""
    pts = np.array([[1.0, 0.0], [-0.6, 0.55], [-0.6, -0.55]]) * size
    c, s = np.cos(theta), np.sin(theta)
    return pts @ np.array([[c, s], [-s, c]]) + (x, y)


def write_video(
    trajectories: Sequence[Trajectory],
    labels: Sequence[str],
    path: str | Path,
    title: str = "",
    speed: float = DEFAULT_SPEED,
    fps: int = DEFAULT_FPS,
    dpi: int = 80,
) -> Path:
    """An mp4 of ``trajectories`` (same episode, one panel each) at ``speed`` x real time.

    :return: the file written.
    """
    import imageio_ffmpeg
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(trajectories)
    fig = Figure(figsize=(3.6 * n, 3.8), dpi=dpi, constrained_layout=True)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(1, n, squeeze=False)[0]
    everything = np.concatenate([np.concatenate([t.pose[:, :2], t.reference_pose[:, :2]]) for t in trajectories])
    low, high = everything.min(axis=0), everything.max(axis=0)
    pad = 0.08 * float(np.max(high - low)) + 0.2
    size = 0.035 * float(np.max(high - low)) + 0.05
    moving = []
    for ax, traj, label in zip(axes, trajectories, labels):
        ax.plot(traj.reference_pose[:, 0], traj.reference_pose[:, 1], color="0.7", lw=1.2)
        ax.set(xlim=(low[0] - pad, high[0] + pad), ylim=(low[1] - pad, high[1] + pad), aspect="equal")
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
        (trail,) = ax.plot([], [], color="tab:blue", lw=1.2, animated=True)
        (ref,) = ax.plot([], [], "o", color="tab:red", ms=4, animated=True)
        robot = matplotlib.patches.Polygon(_robot_outline(0, 0, 0, size), closed=True, color="tab:blue", animated=True)
        ax.add_patch(robot)
        clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=8, animated=True)
        moving.append((ax, traj, trail, ref, robot, clock))
    if title:
        fig.suptitle(title, fontsize=10)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    width, height = canvas.get_width_height()
    duration = max(float(t.t[-1]) for t in trajectories)
    times = np.arange(0.0, duration + 1e-9, speed / fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=fps, quality=6, macro_block_size=1, output_params=["-loglevel", "error"]
    )
    writer.send(None)
    try:
        for frame_index, now in enumerate(times):
            canvas.restore_region(background)
            for ax, traj, trail, ref, robot, clock in moving:
                k = min(int(np.searchsorted(traj.t, now, side="right")) - 1, len(traj.t) - 1)
                trail.set_data(traj.pose[: k + 1, 0], traj.pose[: k + 1, 1])
                ref.set_data([traj.reference_pose[k, 0]], [traj.reference_pose[k, 1]])
                robot.set_xy(_robot_outline(*traj.pose[k], size))
                artists = [trail, ref, robot]
                if frame_index % 5 == 0:  # text is the costly artist: refreshed 5 times a video second
                    err = float(np.hypot(*traj.tracking_error[k, :2]))
                    clock.set_text(f"t {traj.t[k]:4.1f} s  |e| {100 * err:.2f} cm")
                artists.append(clock)
                for artist in artists:
                    ax.draw_artist(artist)
            frame = np.asarray(canvas.buffer_rgba())[:, :, :3]
            writer.send(np.ascontiguousarray(frame))
    finally:
        writer.close()
    return path


def best_family(stats: Sequence[dict[str, Any]], families: Sequence[str], group: str = "paper") -> str | None:
    """The agent family with the highest IQM normalized score in ``group`` (None without agents)."""
    rows = [s for s in stats if s["group"] == group and s["policy"] in families]
    return max(rows, key=lambda s: s["iqm"])["policy"] if rows else None


def video_job(sources: Sequence[tuple[str, str | None, str | None]], item: Any, path: str) -> str:
    """Roll every policy out on ``item``'s first seed and write the video (a picklable job)."""
    from agents.suite import PolicySpec
    from baselines.rollout import rollout

    trajectories, labels = [], []
    for source, family, run in sources:
        spec = PolicySpec(source, family, run)
        env = item.make_env(**spec.env_kwargs)
        trajectories.append(rollout(spec.build(env), env, seed=item.seeds[0], policy_name=spec.name))
        labels.append(spec.name)
        env.close()
    return str(write_video(trajectories, labels, path, title=f"{item.label} (x{DEFAULT_SPEED:g} real time)"))


def render_videos(
    specs: Sequence[Any],
    suite: Sequence[Any],
    stats: Sequence[dict[str, Any]],
    out_dir: str | Path,
    backend: str = "local",
    workers: int | None = None,
) -> list[Path]:
    """``out_dir/<scenario>.mp4`` for every paper scenario of ``suite``: ADRC+MPC, the terminal controller (when
    benchmarked) and the first run of the best agent family (:func:`best_family`), side by side."""
    from agents.parallel import run_tasks
    from wmr_gym.references import PAPER_SCENARIOS

    agents = [s for s in specs if s.agent is not None]
    best = best_family(stats, [s.family for s in agents])
    chosen = [s for s in specs if s.name in ("adrc-mpc", "terminal")]
    if best is not None:
        chosen.append(next(s for s in agents if s.family == best))
    sources = [(s.source, *((s.family, s.run) if s.grouped else (None, None))) for s in chosen]
    items = [i for i in suite if i.scenario in PAPER_SCENARIOS]
    jobs = [(sources, item, str(Path(out_dir) / f"{item.label}.mp4")) for item in items]
    return [Path(p) for p in run_tasks(video_job, jobs, backend=backend, workers=workers)]
