"""CLI: ``softrom draw`` — a picture of the robot a config describes, to check it at a glance.

``softrom draw --config C [--mesh M] [--png ROBOT.png] [--vtu ROBOT.vtu]``
    Loads the config's robot and draws its mesh (the boundary faces), the fixed nodes, the
    end effector, every cable's path (pull point, then its points in order) and every
    cavity's surface, in a 3-D view and the three axis-aligned projections (PNG, default
    ``<config>-robot.png``). ``--vtu`` also writes one VTU file for ParaView with the tets,
    the cable paths (line cells) and the cavity surfaces (triangle cells); cell data
    ``part`` numbers them: 0 the body, then the cables, then the cavities, in config order
    (``--json`` lists the parts in that order).

Exit codes: 0 ok, 1 a file cannot be written, 2 bad config.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import EXIT_FAILURE, Options, common_options, handle_errors

__all__ = ["actuator_geometry", "boundary_faces", "part_names", "register", "robot_vtu"]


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


def draw_robot(robot: Any, path: Path, title: str) -> None:
    """Write the picture described in the module docstring to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    x = robot.points
    faces = boundary_faces(robot.tets)
    cables, cavities = actuator_geometry(robot)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fixed = x[np.asarray(robot.fixed_nodes, dtype=int)]
    tip = x[int(robot.end_effector)]
    fig = plt.figure(figsize=(12, 9))
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    ax3.add_collection3d(Poly3DCollection(x[faces], facecolor=(0.8, 0.8, 0.85, 0.15),
                                          edgecolor=(0.4, 0.4, 0.5, 0.15), linewidth=0.2))
    views = [(ax3, (0, 1, 2))] + [(fig.add_subplot(2, 2, i + 2), axes) for i, axes in
                                  enumerate([(0, 1), (0, 2), (1, 2)])]
    for ax, axes in views:
        if len(axes) == 2:
            # The projected surface edges show the outline without a 3-D renderer.
            edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                                      faces[:, [2, 0]]]), axis=1), axis=0)
            from matplotlib.collections import LineCollection

            ax.add_collection(LineCollection(x[edges][:, :, list(axes)], colors="0.75",
                                             linewidths=0.3))
        ax.scatter(*fixed[:, list(axes)].T, s=4, c="tab:blue", label="fixed nodes")
        ax.scatter(*tip[list(axes)], s=80, marker="*", c="tab:red", label="end effector")
        for i, (name, pts) in enumerate(cables):
            c = colours[i % len(colours)]
            ax.plot(*pts[:, list(axes)].T, "-o", ms=2, lw=1.2, color=c, label=f"cable {name}")
        for j, (name, verts, tris) in enumerate(cavities):
            c = colours[(len(cables) + j) % len(colours)]
            if len(axes) == 3:
                ax.add_collection3d(Poly3DCollection(verts[tris], facecolor=c, alpha=0.35,
                                                     edgecolor="none"))
                ax.scatter([], [], [], c=c, label=f"cavity {name}")
            else:
                ax.scatter(*verts[:, list(axes)].T, s=1, c=c, label=f"cavity {name}")
        names = "xyz"
        ax.set_xlabel(f"{names[axes[0]]} (mm)")
        ax.set_ylabel(f"{names[axes[1]]} (mm)")
        if len(axes) == 3:
            ax.set_zlabel("z (mm)")
            lo, hi = x.min(axis=0), x.max(axis=0)
            centre, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_zlim(centre[2] - half, centre[2] + half)
        else:
            ax.set_aspect("equal", adjustable="datalim")
            ax.autoscale_view()
    ax3.legend(loc="upper left", fontsize=7, bbox_to_anchor=(-0.1, 1.05))
    fig.suptitle(f"{title}: {x.shape[0]} nodes, {len(robot.tets)} tets, "
                 f"{len(cables)} cables, {len(cavities)} cavities")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@click.command("draw")
@common_options
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Picture to write (default: <config name>-robot.png).")
@click.option("--vtu", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the body, cable paths and cavity surfaces as one VTU file.")
@handle_errors
def draw_cmd(opts: Options, png: Path | None, vtu: Path | None) -> None:
    """Draw the robot of a config: mesh, fixed nodes, end effector, cables and cavities."""
    import meshio
    from softrom.pipeline.config import load_config

    config = load_config(opts.config, mesh=opts.mesh)
    robot = config.robot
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
