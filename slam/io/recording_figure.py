"""A still, top-down picture of a rerun recording (``python -m slam.view RUN_DIR --png FILE``), for a machine
without a display or a page that cannot embed the viewer.

Read back with rerun's own reader, so the picture shows what the recording holds: the map points, the ground
truth, the estimated path, the keyframes, the reference run's keyframes and the loop and cross-session
closures. Top-down is the x-z plane of the recording's world (camera axes: x right, y down, z forward).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .recording import import_rerun

MAX_MAP_POINTS = 20000   # drawn; a random subset beyond it (the picture is a sketch)


def read_static(path: str | Path) -> dict[str, list]:
    """Entity path -> the rows of every component column it logged, ``{"/world/map": {"Points3D:positions":
    [row, ...]}}`` (static and per-frame alike)."""
    import_rerun()
    from rerun.chunk import RrdReader

    out: dict = {}
    for ch in RrdReader(str(path)).stream():
        batch = ch.to_record_batch()
        cols = out.setdefault(ch.entity_path, {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def _first(ents: dict, entity: str, column: str) -> list:
    rows = [r for r in ents.get(entity, {}).get(column, []) if r]
    return rows[0] if rows else []


def _points(ents: dict, entity: str) -> np.ndarray:
    """(N, 3) positions of an entity's first Points3D row (empty when absent)."""
    return np.asarray(_first(ents, entity, "Points3D:positions"), float).reshape(-1, 3)


def _strip(ents: dict, entity: str) -> np.ndarray:
    """(N, 3) vertices of an entity's first line strip (empty when absent)."""
    return np.asarray((_first(ents, entity, "LineStrips3D:strips") or [[]])[0], float).reshape(-1, 3)


def _frame_the_path(ax, ents: dict, margin: float = 0.15, least: float = 10.0) -> None:
    """Axis limits around the paths and keyframes (far, stray map points would shrink them to a dot)."""
    xz = [_strip(ents, e) for e in ("/world/ground_truth", "/world/trajectory")]
    xz += [_points(ents, e) for e in ("/world/keyframes", "/world/reference/keyframes")]
    xz = np.concatenate(xz)[:, [0, 2]]
    if not len(xz):
        return
    lo, hi = xz.min(axis=0), xz.max(axis=0)
    pad = np.maximum((hi - lo) * margin, least)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])


def draw_overview(path: str | Path, png: str | Path, title: str = "") -> Path:
    """Write the top-down picture of recording ``path`` to ``png``; returns ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ents = read_static(path)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    pts = _points(ents, "/world/map")
    if len(pts) > MAX_MAP_POINTS:
        pts = pts[np.random.default_rng(0).choice(len(pts), MAX_MAP_POINTS, replace=False)]
    ax.scatter(pts[:, 0], pts[:, 2], s=0.3, c="0.75", lw=0, label=f"map points ({len(pts)})")
    for entity, style, label in (("/world/ground_truth", dict(c="0.3", lw=1.0, ls="--"), "ground truth"),
                                 ("/world/trajectory", dict(c="tab:blue", lw=1.6), "estimate")):
        strip = _strip(ents, entity)
        if len(strip):
            ax.plot(strip[:, 0], strip[:, 2], label=label, **style)
    for entity, colour, label in (("/world/keyframes", "tab:blue", "keyframes"),
                                  ("/world/reference/keyframes", "tab:purple", "reference keyframes")):
        k = _points(ents, entity)
        if len(k):
            ax.scatter(k[:, 0], k[:, 2], s=9, c=colour, label=f"{label} ({len(k)})", zorder=3)
    for entity, colour, label in (("/world/closures/loop", "tab:green", "loop closures"),
                                  ("/world/closures/cross_session", "magenta", "cross-session closures")):
        segs = [np.asarray(s, float) for s in _first(ents, entity, "LineStrips3D:strips")]
        for i, s in enumerate(segs):
            ax.plot(s[:, 0], s[:, 2], c=colour, lw=0.8, label=f"{label} ({len(segs)})" if i == 0 else None)
    _frame_the_path(ax, ents)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(title or Path(path).parent.name)
    ax.legend(loc="best", fontsize=7, markerscale=2)
    fig.tight_layout()
    fig.savefig(png, format="png")
    plt.close(fig)
    return Path(png)
