"""CLI: ``softrom draw`` — a picture of the robot a config describes, to check it at a glance.

``softrom draw --config C [--mesh M] [--png ROBOT.png] [--vtu ROBOT.vtu]``
    Loads the config's robot and draws its mesh (the boundary faces), the fixed nodes, the
    end effector, every cable's path (pull point, then its points in order), every
    cavity's surface and every stiff layer (``[[robot.materials]]``: the surface of its
    tets), in a 3-D view and the three axis-aligned projections (PNG, default
    ``<config>-robot.png``). Each part has its own colour and one legend entry, by name;
    every view is fitted to the body with equal scales, and the views are laid out in a
    grid, a row or a column, whichever draws the robot largest. What loading the mesh
    notes (ignored cells, dropped nodes) is printed as ``warning: ...`` lines on stderr.
    ``--vtu`` also writes one VTU file for ParaView with the tets, the cable paths (line
    cells) and the cavity surfaces (triangle cells); cell data ``part`` numbers them: 0 the
    body, then the cables, then the cavities, in config order (``--json`` lists the parts in
    that order).

Exit codes: 0 ok, 1 a file cannot be written, 2 bad config.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import EXIT_FAILURE, Options, common_options, handle_errors

__all__ = ["actuator_geometry", "boundary_faces", "legend_entries", "part_colours", "part_names",
           "register", "robot_figure", "robot_vtu", "view_grid"]


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles of the mesh surface: the tet faces that belong to one tet only.

    Parameters
    ----------
    tets : ndarray of int, shape (E, 4)

    Returns
    -------
    ndarray of int64, shape (F, 3)
    """
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]],
                            tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, first, count = np.unique(key, axis=0, return_index=True, return_counts=True)
    return faces[np.sort(first[count == 1])].astype(np.int64)


def actuator_geometry(robot: Any, q: np.ndarray | None = None
                      ) -> tuple[list[tuple[str, np.ndarray]],
                                 list[tuple[str, np.ndarray, np.ndarray]]]:
    """Where the cables run and the cavities are, at rest or in the deformed state ``q``.

    Parameters
    ----------
    robot : softrom.fem.Robot
    q : ndarray, shape (3N,), optional
        Node positions, mm; default the rest positions.

    Returns
    -------
    cables : list of (name, path (n, 3) mm)
        The pull point first when the cable has one, then its points in order.
    cavities : list of (name, vertices (n, 3) mm, triangles (t, 3))
    """
    x = robot.points if q is None else np.asarray(q, dtype=float).reshape(-1, 3)
    cables = []
    for c in robot.cables:
        path = np.einsum("pj,pjk->pk", c.point_weights, x[c.point_nodes])
        if c.pull_point is not None:
            path = np.vstack([c.pull_point, path])
        cables.append((c.name, path))
    cavities = [(cav.name, np.einsum("pj,pjk->pk", cav.weights, x[cav.nodes]),
                 cav.triangles) for cav in getattr(robot, "cavities", ())]
    return cables, cavities


def robot_vtu(robot: Any, q: np.ndarray | None = None, v: np.ndarray | None = None) -> Any:
    """A meshio mesh of the body's tets, the cable paths and the cavity surfaces.

    Points are the nodes, then each cable's path, then each cavity's vertices; cell data
    ``part`` is 0 for the tets, 1… for the cables, then the cavities (config order). With
    ``q`` the point data ``displacement`` (mm) from rest, with ``v`` (mm/s) ``velocity``
    (a pull point, fixed in space, has none).
    """
    import meshio

    x = robot.points if q is None else np.asarray(q, dtype=float).reshape(-1, 3)
    cables, cavities = actuator_geometry(robot, q)
    points, blocks, parts = [x], [("tetra", robot.tets)], [0]
    offset = x.shape[0]
    for _, path in cables:
        points.append(path)
        segments = offset + np.c_[np.arange(len(path) - 1), np.arange(1, len(path))]
        blocks.append(("line", segments))
        parts.append(len(parts))
        offset += len(path)
    for _, vertices, triangles in cavities:
        points.append(vertices)
        blocks.append(("triangle", offset + triangles))
        parts.append(len(parts))
        offset += len(vertices)
    part = [np.full(len(cells), p, dtype=np.int32) for (_, cells), p in zip(blocks, parts,
                                                                              strict=True)]
    point_data = {}
    if q is not None:
        rest_cables, rest_cavities = actuator_geometry(robot)
        rest = np.vstack([robot.points, *(p for _, p in rest_cables),
                          *(vx for _, vx, _ in rest_cavities)])
        point_data["displacement"] = np.vstack(points) - rest
    if v is not None:
        vel = np.asarray(v, dtype=float).reshape(-1, 3)
        rows = [vel]
        for c in robot.cables:
            if c.pull_point is not None:
                rows.append(np.zeros((1, 3)))
            rows.append(np.einsum("pj,pjk->pk", c.point_weights, vel[c.point_nodes]))
        rows += [np.einsum("pj,pjk->pk", cav.weights, vel[cav.nodes])
                 for cav in getattr(robot, "cavities", ())]
        point_data["velocity"] = np.vstack(rows)
    return meshio.Mesh(np.vstack(points), blocks, point_data=point_data,
                       cell_data={"part": part})


def part_names(robot: Any) -> list[str]:
    """Names of the parts of :func:`robot_vtu`, by part number."""
    return (["body"] + [f"cable {c.name}" for c in robot.cables]
            + [f"cavity {c.name}" for c in getattr(robot, "cavities", ())])


#: Colours of the parts every robot has; actuators and stiff layers take :data:`PALETTE`.
BODY_COLOUR = "0.6"
FIXED_COLOUR = "black"
TIP_COLOUR = "tab:red"

#: Colours of the cables, cavities and stiff layers, in that order: tab10 without its red
#: (the end effector) and grey (the body), then their lighter tab20 partners.
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
           "tab:olive", "tab:cyan", "#aec7e8", "#ffbb78", "#98df8a", "#c5b0d5", "#c49c94",
           "#f7b6d2", "#dbdb8d", "#9edae5")


def _tint(colour: tuple[float, float, float]) -> tuple[float, float, float]:
    """The light opaque shade of ``colour`` that fills a stiff layer in the projections."""
    return tuple(float(v) for v in 0.35 * np.asarray(colour) + 0.65)


def _plural(n: int, singular: str, plural: str | None = None) -> str:
    return f"{n} {singular if n == 1 else plural or singular + 's'}"


def _label(kind: str, name: str) -> str:
    """``"cable A"``, but a name that already says what it is stands alone (``cableL0``,
    ``stiff_layer``), so no label reads ``cable cable``."""
    word = kind.split()[-1]
    return name if word in name.lower().replace("_", " ") else f"{kind} {name}"


def part_colours(n: int) -> list[tuple[float, float, float]]:
    """``n`` distinct RGB colours for the actuators and layers, none of them the body's, the
    fixed nodes' or the end effector's: :data:`PALETTE`, then evenly spaced hues."""
    from matplotlib.colors import hsv_to_rgb, to_rgb

    colours = [to_rgb(c) for c in PALETTE[:n]]
    extra = n - len(colours)
    colours += [tuple(float(v) for v in hsv_to_rgb((k / extra, 0.65, 0.8)))
                for k in range(max(extra, 0))]
    return colours


def legend_entries(robot: Any) -> list[tuple[str, Any]]:
    """The legend of :func:`robot_figure`: ``(label, colour)`` of the body, the fixed nodes,
    the end effector, every cable, every cavity and every stiff layer, in that order
    (actuators and layers in config order, each by its name)."""
    from matplotlib.colors import to_rgb

    named = ([("cable", c.name) for c in robot.cables]
             + [("cavity", c.name) for c in getattr(robot, "cavities", ())]
             + [("stiff layer", m.name) for m in getattr(robot, "materials", ())])
    fixed = len(robot.fixed_nodes)
    return ([("body", to_rgb(BODY_COLOUR)),
             (_plural(fixed, "fixed node"), to_rgb(FIXED_COLOUR)),
             (f"end effector (node {int(robot.end_effector)})", to_rgb(TIP_COLOUR))]
            + [(_label(kind, name), colour)
               for (kind, name), colour in zip(named, part_colours(len(named)), strict=True)])


def _leave_box(inside: np.ndarray, outside: np.ndarray, lo: np.ndarray, hi: np.ndarray
               ) -> np.ndarray:
    """Where the segment from ``inside`` towards ``outside`` leaves the box [lo, hi]."""
    d = outside - inside
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - inside) / d, np.where(d < 0, (lo - inside) / d, np.inf))
    return inside + min(1.0, float(t.min())) * d


def _edges(faces: np.ndarray) -> np.ndarray:
    """The distinct edges (n, 2) of triangles (F, 3)."""
    return np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                             faces[:, [2, 0]]]), axis=1), axis=0)


#: The axis-aligned projections beside the 3-D view: x-y, x-z, y-z.
PROJECTIONS = ((0, 1), (0, 2), (1, 2))


def view_grid(extent: np.ndarray, area: tuple[float, float]) -> tuple[int, int]:
    """Rows and columns of the four views that draw the robot largest.

    Parameters
    ----------
    extent : ndarray, shape (3,)
        The robot's size along x, y, z, mm.
    area : (float, float)
        Width and height the views share, inches.

    Returns
    -------
    (rows, cols)
        One of (2, 2), (1, 4), (4, 1): the one whose smallest scale (inches per mm) over
        the projections, each drawn with equal axes in its cell, is largest; a tall robot
        gets a row of views, a long flat one a column.
    """
    extent = np.maximum(np.asarray(extent, dtype=float), 1e-9)

    def scale(rows: int, cols: int) -> float:
        w, h = area[0] / cols, area[1] / rows
        return min(min(w / extent[a], h / extent[b]) for a, b in PROJECTIONS)

    return max(((2, 2), (1, 4), (4, 1)), key=lambda grid: scale(*grid))


def robot_figure(robot: Any, title: str) -> Any:
    """The picture of the module docstring as a matplotlib figure.

    Every view is fitted to the body's extent (a small margin around it) with equal scales
    on its axes; a cable's segment to a pull point outside that box is cut at the box. One
    legend, beside the views, names every part in its colour (:func:`legend_entries`).
    """
    # A bare Figure (no pyplot): no GUI backend is chosen and no global figure is kept.
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    x = robot.points
    faces = boundary_faces(robot.tets)
    cables, cavities = actuator_geometry(robot)
    layers = [(m.name, boundary_faces(robot.tets[m.tets]))
              for m in getattr(robot, "materials", ())]
    entries = legend_entries(robot)
    body_c, fixed_c, tip_c = (c for _, c in entries[:3])
    cable_c = [c for _, c in entries[3:3 + len(cables)]]
    cavity_c = [c for _, c in entries[3 + len(cables):3 + len(cables) + len(cavities)]]
    layer_c = [c for _, c in entries[3 + len(cables) + len(cavities):]]
    fixed = x[np.asarray(robot.fixed_nodes, dtype=int)]
    tip = x[int(robot.end_effector)]
    lo, hi = x.min(axis=0), x.max(axis=0)
    pad = 0.04 * float((hi - lo).max())
    lo, hi = lo - pad, hi + pad
    paths = []
    for (_, path), cable in zip(cables, robot.cables, strict=True):
        if cable.pull_point is not None and not np.all((path[0] >= lo) & (path[0] <= hi)):
            path = np.vstack([_leave_box(path[1], path[0], lo, hi), path[1:]])
            paths.append((path, path[1:]))
        else:
            paths.append((path, path))
    names = "xyz"
    size = (13.0, 9.0)
    rows, cols = view_grid(hi - lo, (size[0] - 2.0, size[1]))
    fig = Figure(figsize=size, layout="constrained")
    ax3 = fig.add_subplot(rows, cols, 1, projection="3d")
    views = [(ax3, (0, 1, 2))] + [(fig.add_subplot(rows, cols, i + 2), axes)
                                  for i, axes in enumerate(PROJECTIONS)]
    for ax, axes in views:
        a = list(axes)
        if len(axes) == 3:
            ax.add_collection3d(Poly3DCollection(x[faces], facecolor=(*body_c, 0.12),
                                                 edgecolor=(*body_c, 0.25), linewidth=0.2))
            for (_, tris), c in zip(layers, layer_c, strict=True):
                ax.add_collection3d(Poly3DCollection(x[tris], facecolor=(*c, 0.3),
                                                     edgecolor="none"))
            for (_, verts, tris), c in zip(cavities, cavity_c, strict=True):
                ax.add_collection3d(Poly3DCollection(verts[tris], facecolor=(*c, 0.4),
                                                     edgecolor="none"))
        else:
            # A layer is a region in a light opaque tint under the body's edges: its own
            # edges would hide the body's, and translucent faces would darken where they
            # overlap. Projected surface edges show outlines without a 3-D renderer.
            for (_, tris), c in zip(layers, layer_c, strict=True):
                ax.add_collection(PolyCollection(x[tris][:, :, a], facecolors=[_tint(c)],
                                                 edgecolors=[_tint(c)], linewidths=0.3))
            ax.add_collection(LineCollection(x[_edges(faces)][:, :, a], colors=[body_c],
                                             linewidths=0.3))
            for (_, verts, tris), c in zip(cavities, cavity_c, strict=True):
                ax.add_collection(LineCollection(verts[_edges(tris)][:, :, a], colors=[c],
                                                 linewidths=0.5))
        ax.scatter(*fixed[:, a].T, s=6, marker="s", color=fixed_c, linewidths=0)
        ax.scatter(*tip[a, None], s=90, marker="*", color=tip_c, zorder=5)
        for (line, points), c in zip(paths, cable_c, strict=True):
            ax.plot(*line[:, a].T, "-", lw=1.2, color=c)
            ax.plot(*points[:, a].T, "o", ms=2.5, color=c)
        ax.set_xlabel(f"{names[axes[0]]} (mm)")
        ax.set_ylabel(f"{names[axes[1]]} (mm)")
        ax.set_xlim(lo[axes[0]], hi[axes[0]])
        ax.set_ylim(lo[axes[1]], hi[axes[1]])
        if len(axes) == 3:
            ax.set_zlabel("z (mm)")
            ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(hi - lo)
            # Fewer ticks on the short sides, whose labels would run into each other.
            for axis, length in zip((ax.xaxis, ax.yaxis, ax.zaxis), hi - lo, strict=True):
                axis.set_major_locator(MaxNLocator(max(2, round(4 * length / (hi - lo).max()))))
        else:
            ax.set_aspect("equal", adjustable="box")
    handles = [Patch(facecolor=(*body_c, 0.3), edgecolor=body_c),
               Line2D([], [], ls="none", marker="s", ms=4, color=fixed_c),
               Line2D([], [], ls="none", marker="*", ms=10, color=tip_c)]
    handles += [Line2D([], [], marker="o", ms=3, lw=1.2, color=c) for c in cable_c]
    handles += [Patch(facecolor=(*c, 0.4), edgecolor=c) for c in cavity_c]
    handles += [Patch(facecolor=_tint(c), edgecolor=c) for c in layer_c]
    fig.legend(handles, [label for label, _ in entries], loc="outside right upper",
               fontsize=8)
    counts = [_plural(x.shape[0], "node"), _plural(len(robot.tets), "tet")]
    counts += [_plural(n, kind, plural) for n, kind, plural in (
        (len(cables), "cable", None), (len(cavities), "cavity", "cavities"),
        (len(layers), "stiff layer", None)) if n]
    fig.suptitle(f"{title}: {', '.join(counts)}")
    return fig


def draw_robot(robot: Any, path: Path, title: str) -> None:
    """Write :func:`robot_figure` to ``path`` (PNG)."""
    robot_figure(robot, title).savefig(path, dpi=110, format="png")


@click.command("draw")
@common_options
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Picture to write (default: <config name>-robot.png).")
@click.option("--vtu", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the body, cable paths and cavity surfaces as one VTU file.")
@handle_errors
def draw_cmd(opts: Options, png: Path | None, vtu: Path | None) -> None:
    """Draw the robot of a config: mesh, fixed nodes, end effector, cables, cavities, layers."""
    import meshio
    from softrom.pipeline.config import load_config

    # What the mesh reader notes (cells it ignores, nodes it drops) is true and worth
    # saying, but as one line each, not as a Python warning with its source line.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        config = load_config(opts.config, mesh=opts.mesh)
        robot = config.robot
    for w in caught:
        click.echo(f"warning: {w.message}", err=True)
    png = png or Path(f"{config.name}-robot.png")
    written = []
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        tmp = png.with_name(png.name + ".tmp.png")
        draw_robot(robot, tmp, config.name)
        os.replace(tmp, png)
        written.append(str(png))
        if vtu is not None:
            tmp = vtu.with_name(vtu.name + ".tmp.vtu")
            meshio.write(tmp, robot_vtu(robot))
            os.replace(tmp, vtu)
            written.append(str(vtu))
    except OSError as exc:
        click.echo(f"error: {exc.filename or png}: cannot write ({exc.strerror or exc})",
                   err=True)
        raise SystemExit(EXIT_FAILURE) from None
    if opts.json:
        click.echo(json.dumps({"written": written, "nodes": int(robot.points.shape[0]),
                               "parts": part_names(robot)}))
    elif not opts.quiet:
        click.echo(f"wrote {', '.join(written)}")


def register(main: click.Group) -> None:
    """Add ``draw`` to the softrom group."""
    main.add_command(draw_cmd, "draw")
