"""Top-down pictures of a task (matplotlib, y up): map, route, spawn, cars."""

from __future__ import annotations

import numpy as np

from .geometry import lane_edges


def draw_map(ax, road_map, alpha: float = 1.0) -> None:
    from matplotlib.patches import Polygon

    for lane in road_map.lanes.values():
        left, right = lane_edges(lane.points, lane.width)
        ax.add_patch(Polygon(np.vstack([left, right[::-1]]), closed=True, fc="#3a3a3a", ec="none", alpha=alpha, zorder=1))
    for poly in road_map.junction_polygons:
        ax.add_patch(Polygon(poly, closed=True, fc="#3a3a3a", ec="none", alpha=alpha, zorder=1))
    for poly in road_map.islands:
        ax.add_patch(Polygon(poly, closed=True, fc="#b9d7a8", ec="none", zorder=1.5))
    for line in road_map.marking_solid:
        ax.plot(line[:, 0], line[:, 1], color="white", lw=0.6, zorder=2)
    for line in road_map.marking_dashed:
        ax.plot(line[:, 0], line[:, 1], color="white", lw=0.5, ls=(0, (4, 4)), zorder=2)


def draw_elevation(ax, road_map) -> None:
    if road_map.flat:
        return
    b = road_map.bounds(margin=30.0)
    xs = np.linspace(b[0], b[2], 200)
    ys = np.linspace(b[1], b[3], 200)
    X, Y = np.meshgrid(xs, ys)
    Z = road_map.elevation(X, Y)
    cs = ax.contourf(X, Y, Z, levels=12, cmap="terrain", alpha=0.45, zorder=0)
    ax.figure.colorbar(cs, ax=ax, fraction=0.04, label="elevation [m]")


def draw_vehicle(ax, v, color, z=5) -> None:
    from matplotlib.patches import Polygon

    c, s = np.cos(v.heading), np.sin(v.heading)
    L, W = v.LENGTH / 2, v.WIDTH / 2
    corners = np.array([[L, W], [L, -W], [-L, -W], [-L, W]])
    pts = v.position + corners @ np.array([[c, s], [-s, c]])
    ax.add_patch(Polygon(pts, closed=True, fc=color, ec="black", lw=0.4, zorder=z))


def render_world(world, out: str | None = None, title: str | None = None, path_xy: np.ndarray | None = None, path_color=None):
    """Draw a world's map, route, start, destination and cars. Returns an RGB
    array [H, W, 3] (uint8) or writes a PNG to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rm = world.road_map
    b = rm.bounds(margin=15.0)
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * (b[3] - b[1]) / max(b[2] - b[0], 1) + 0.6))
    ax.set_facecolor("#b9d7a8")
    draw_elevation(ax, rm)
    draw_map(ax, rm)
    route = world.route
    ss = np.linspace(world.s0, world.dest_s, 200)
    rp = route.position_at(ss)
    ax.plot(rp[:, 0], rp[:, 1], color="#2f7dd1", lw=2.2, alpha=0.85, zorder=3, label="route")
    if path_xy is not None:
        if path_color is not None:
            sc = ax.scatter(path_xy[:, 0], path_xy[:, 1], c=path_color, cmap="plasma", s=6, zorder=6)
            fig.colorbar(sc, ax=ax, fraction=0.04, label="log10 u(y*)")
        else:
            ax.plot(path_xy[:, 0], path_xy[:, 1], color="#ff8c00", lw=1.6, zorder=6, label="driven")
    for v in world.traffic():
        draw_vehicle(ax, v, "#e9c46a")
    draw_vehicle(ax, world.ego, "#e63946", z=7)
    start = route.position_at(world.s0)
    ax.scatter([start[0]], [start[1]], marker="o", s=70, c="#e63946", zorder=8, label="start (ego)")
    ax.scatter([world.destination[0]], [world.destination[1]], marker="*", s=220, c="#2a9d8f", ec="black", zorder=8, label="destination")
    ax.set_xlim(b[0], b[0] + max(b[2] - b[0], 1))
    ax.set_ylim(b[1], b[1] + max(b[3] - b[1], 1))
    ax.set_aspect("equal")
    ax.set_title(title or f"{world.task.short_id}: {world.task.description}", fontsize=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=4, fontsize=7, framealpha=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    if out:
        fig.savefig(out, dpi=110)
        plt.close(fig)
        return None
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
