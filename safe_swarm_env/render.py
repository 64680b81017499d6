"""Matplotlib drawing of a swarm episode (rgb_array and human) and the GIF/MP4 writer.

Rendering is off the step's hot path: nothing here is imported until an env renders.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

_TRAIL = 400  # positions kept per robot trail [steps]
_HEADING = 0.25  # heading arrow length [m]
_MARGIN = 0.6  # space kept around the scene and the robots [m]
_PANEL_SECONDS = 1.0  # shortest time axis of the side panels [s]


class SwarmRenderer:
    """Draws robots (safety radius D_s/2, heading), obstacles, formation edges, goals, trails and a
    panel of the minimum barrier and the largest shield intervention over time.

    Artists are created once per scene and updated in place; ``draw`` returns (H, W, 3) uint8.
    """

    def __init__(self, human: bool = False, fps: int = 25, size=(8.0, 5.0), dpi: int = 80) -> None:
        import matplotlib

        if human:
            import matplotlib.pyplot as plt

            self.fig = plt.figure(figsize=size, dpi=dpi)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=size, dpi=dpi)
            FigureCanvasAgg(self.fig)
        self._matplotlib = matplotlib
        self.human = human
        self.fps = fps
        self._scene = None

    def _build(self, env) -> None:
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle

        fig, sc, cfg = self.fig, env.scenario, env.shield_config
        fig.clear()
        ax = fig.add_axes((0.05, 0.08, 0.6, 0.86))
        self.ax = ax
        pts = np.concatenate([sc.states[:, :2], sc.goals, env.state()[:, :2]])
        if sc.obstacles.shape[0]:
            pts = np.concatenate(
                [pts, sc.obstacles[:, :2] + sc.obstacles[:, 2:3], sc.obstacles[:, :2] - sc.obstacles[:, 2:3]]
            )
        self._lo, self._hi = pts.min(axis=0) - _MARGIN, pts.max(axis=0) + _MARGIN
        self._frame_limits()
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"{sc.name}  shield={env.shield}  N={env.n}", fontsize=10)
        ax.tick_params(labelsize=7)
        for x, y, r in sc.obstacles:
            ax.add_patch(Circle((x, y), r, color="0.45", zorder=1))
        ax.plot(sc.goals[:, 0], sc.goals[:, 1], "x", color="0.6", ms=5, zorder=1)
        colors = [f"C{k % 10}" for k in range(env.n)]
        self.edges = LineCollection([], colors="0.7", linewidths=1.0, linestyles="--", zorder=2)
        ax.add_collection(self.edges)
        self.trails = LineCollection([], colors=colors, linewidths=0.8, alpha=0.6, zorder=2)
        ax.add_collection(self.trails)
        self.bodies = [
            ax.add_patch(Circle((0, 0), cfg.safe_distance / 2, fc=c, ec="k", alpha=0.35, zorder=3)) for c in colors
        ]
        self.headings = LineCollection([], colors="k", linewidths=1.5, zorder=4)
        ax.add_collection(self.headings)
        self.clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=8)

        self.ax_h = fig.add_axes((0.73, 0.58, 0.25, 0.34))
        self.ax_h.set_title("min barrier h", fontsize=8)
        self.ax_h.axhline(0.0, color="r", lw=0.8)
        (self.line_h,) = self.ax_h.plot([], [], lw=1.0)
        self.ax_u = fig.add_axes((0.73, 0.1, 0.25, 0.34))
        self.ax_u.set_title("max shield intervention", fontsize=8)
        (self.line_u,) = self.ax_u.plot([], [], lw=1.0, color="C3")
        self.ax_u.set_xlabel("t [s]", fontsize=7)
        for a in (self.ax_h, self.ax_u):
            a.tick_params(labelsize=6)
        self._scene = id(sc)

    def draw(self, env) -> np.ndarray:
        """Draw the env's current state; returns the frame (H, W, 3) uint8."""
        if self._scene != id(env.scenario):
            self._build(env)
        states, sc = env.state(), env.scenario
        p, phi = states[:, :2], states[:, 3]
        reach = env.shield_config.safe_distance / 2 + _HEADING  # a robot's disc and heading tick
        if np.any(p - reach < self._lo) or np.any(p + reach > self._hi):  # grow, never shrink: every robot in view
            self._lo = np.minimum(self._lo, p.min(axis=0) - _MARGIN)
            self._hi = np.maximum(self._hi, p.max(axis=0) + _MARGIN)
            self._frame_limits()
        for body, centre in zip(self.bodies, p, strict=True):
            body.center = (float(centre[0]), float(centre[1]))
        tips = p + _HEADING * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        self.headings.set_segments(np.stack([p, tips], axis=1))
        self.edges.set_segments(np.stack([p[sc.graph.edges[:, 0]], p[sc.graph.edges[:, 1]]], axis=1))
        history = env.history
        if history.get("positions"):
            trail = np.array(history["positions"][-_TRAIL:])  # (T, N, 2)
            self.trails.set_segments([trail[:, k] for k in range(env.n)])
        t = env.dt * np.arange(len(history.get("min_barrier", [])))  # the first entry is the reset, t = 0
        if t.size:
            h = np.array(history["min_barrier"])
            u = np.array(history["intervention"])
            for ax, line, y in ((self.ax_h, self.line_h, h), (self.ax_u, self.line_u, u)):
                line.set_data(t, y)
                line.set_marker("o" if t.size == 1 else "")  # one sample (the reset) is a dot, not an empty plot
                finite = y[np.isfinite(y)]
                top = max(float(finite.max()), 0.1) if finite.size else 1.0
                bottom = min(0.0, float(finite.min())) if finite.size else 0.0
                ax.set_xlim(0, max(float(t[-1]), _PANEL_SECONDS))
                ax.set_ylim(bottom - 0.05 * (top - bottom), top + 0.1 * (top - bottom))
        self.clock.set_text(f"t = {env.steps * env.dt:5.2f} s")
        self.fig.canvas.draw()
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
        if self.human and getattr(self.fig.canvas, "required_interactive_framework", None) is not None:
            import matplotlib.pyplot as plt

            plt.pause(1.0 / self.fps)  # a window exists only on an interactive backend; headless just draws
        return frame

    def _frame_limits(self) -> None:
        self.ax.set_xlim(self._lo[0], self._hi[0])
        self.ax.set_ylim(self._lo[1], self._hi[1])

    def close(self) -> None:
        if self.human:
            import matplotlib.pyplot as plt

            plt.close(self.fig)
        self._scene = None


def write_video(frames: list[np.ndarray], path: str | Path, fps: int = 25) -> Path:
    """Write frames (H, W, 3) uint8 to ``path``: .gif via Pillow, .mp4 needs the imageio-ffmpeg package."""
    import imageio.v3 as iio

    path = Path(path)
    if not frames:
        raise ValueError("frames is empty: nothing to write")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    elif suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ValueError("writing .mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg)") from err
        iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264")
    else:
        raise ValueError(f"path must end in .gif or .mp4, got {path.name!r}")
    return path


def record_episode(
    env, policy: Callable[[dict], dict], path: str | Path, seed: int | None = 0, every: int = 5, fps: int | None = None
) -> dict:
    """Run one episode of a parallel env built with render_mode="rgb_array", keep every ``every``-th
    frame and write them to ``path``. Returns a summary: steps, reached, total cost, min distance."""
    if env.render_mode != "rgb_array":
        raise ValueError(f"record_episode needs an env with render_mode='rgb_array', got {env.render_mode!r}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    observations, _ = env.reset(seed=seed)
    frames = [env.render()]
    steps, cost, dmin, reached = 0, 0.0, np.inf, False
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy(observations))
        steps += 1
        cost += sum(i["cost"] for i in infos.values())
        dmin = min(dmin, min(i["min_distance"] for i in infos.values()))
        reached = all(terminations.values())
        if steps % every == 0 or not env.agents:
            frames.append(env.render())
    fps = fps if fps is not None else max(1, round(1.0 / (env.dt * every)))
    write_video(frames, path, fps=fps)
    return {"steps": steps, "reached": reached, "total_cost": cost, "min_distance": dmin, "frames": len(frames)}
