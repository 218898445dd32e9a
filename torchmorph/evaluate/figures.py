"""Figures drawn offscreen with matplotlib (Agg): mode variations, metric curves, error heat maps.

Each function writes one PNG atomically and returns its path. Meshes are shaded with a
directional light; +y is up and the face looks along +z (the library's convention).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..io import atomic_path

#: Named views, ``(elevation, azimuth)`` degrees of the camera about the face: azimuth about the
#: +y axis from the front (+z, where the face looks), 90 from the subject's left (+x).
VIEWS = {"frontal": (0.0, 0.0), "profile": (0.0, 90.0)}
#: The light's direction, ``(azimuth, elevation)`` degrees from the camera's: above the camera and
#: to the viewer's left, so that relief shows in a frontal view.
LIGHT_OFFSET = (35.0, 40.0)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=fig.dpi, format="png", bbox_inches="tight")
    _plt().close(fig)
    return path


def _direction(elevation: float, azimuth: float) -> np.ndarray:
    el, az = np.radians(elevation), np.radians(azimuth)
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def _camera(view) -> tuple:
    """``(toward the camera, screen right, screen up)``, orthonormal, for a view name or
    ``(elevation, azimuth)``."""
    el, az = VIEWS[view] if isinstance(view, str) else view
    back = _direction(el, az)
    right = np.cross([0.0, 1.0, 0.0], back)
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-9 else np.array([1.0, 0.0, 0.0])
    return back, right, np.cross(back, right)


def draw_mesh(ax, vertices, faces, values=None, view="frontal", vmin=None, vmax=None, cmap="jet", radius=None):
    """Shaded orthographic render of a mesh on a 2-D axis, seen from ``view`` (a name of
    :data:`VIEWS` or ``(elevation, azimuth)``); ``values (N,)`` colour it (heat map) instead.

    The triangles are projected and drawn far to near (painter's order), as mplot3d does but
    without its per-triangle Python sort (5.6 of the 8.7 s the demo's mode figure took), and as
    one Gouraud triangle mesh with each triangle's colour at its three corners (flat shading):
    one call into Agg instead of a path per triangle, and no background showing through the
    antialiased seams between triangles (white speckles).
    """
    from matplotlib.collections import TriMesh
    from matplotlib.tri import Triangulation

    V = np.asarray(torch.as_tensor(vertices).detach().cpu(), dtype=float)
    F = np.asarray(torch.as_tensor(faces).cpu()).reshape(-1, 3)
    back, right, up = _camera(view)
    c = 0.5 * (V.max(0) + V.min(0))
    r = radius or 0.5 * (V.max(0) - V.min(0)).max()
    ax.set_xlim(c @ right - r, c @ right + r)
    ax.set_ylim(c @ up - r, c @ up + r)
    ax.set_aspect("equal")
    ax.set_axis_off()
    if not len(F):                                  # no triangles (a model of points): its points, far first
        order = np.argsort(V @ back, kind="stable")
        ax.scatter((V @ right)[order], (V @ up)[order], s=2, linewidths=0,
                   c=None if values is None else np.asarray(values, dtype=float)[order],
                   color=[0.80, 0.66, 0.56] if values is None else None, cmap=None if values is None else cmap,
                   vmin=vmin, vmax=vmax)
        return
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    la, le = np.radians(LIGHT_OFFSET)
    light = np.cos(le) * np.cos(la) * back - np.cos(le) * np.sin(la) * right + np.sin(le) * up
    shade = np.clip(0.2 + 0.8 * np.abs(n @ light), 0.0, 1.0)[:, None]      # two-sided
    if values is None:
        col = np.concatenate([shade * [0.92, 0.78, 0.68], np.ones_like(shade)], 1)
    else:
        import matplotlib

        val = np.asarray(values, dtype=float)[F].mean(1)
        lo = np.nanmin(val) if vmin is None else vmin
        hi = np.nanmax(val) if vmax is None else vmax
        col = matplotlib.colormaps[cmap](np.clip((val - lo) / max(hi - lo, 1e-12), 0, 1))
        col[:, :3] *= 0.55 + 0.45 * shade
        col[np.isnan(val)] = [0.6, 0.6, 0.6, 1]
    order = np.argsort((tri @ back).mean(1), kind="stable")           # far first
    uv = np.stack([tri @ right, tri @ up], -1)[order].reshape(-1, 2)  # every triangle its own 3 corners
    mesh = TriMesh(Triangulation(uv[:, 0], uv[:, 1], np.arange(uv.shape[0]).reshape(-1, 3)))
    mesh.set_facecolor(np.repeat(col[order], 3, axis=0))
    ax.add_collection(mesh, autolim=False)


def plot_modes(path, model, n_modes: int = 3, sd: float = 3.0) -> Path:
    """The mean and each of the first modes at ``-sd`` / ``+sd``, frontal and profile."""
    plt = _plt()
    n_modes = min(n_modes, model.num_components)
    cols = 1 + 2 * n_modes
    fig = plt.figure(figsize=(2.4 * cols, 5.0), dpi=100)
    shapes = [("mean", model.mean)]
    for k in range(n_modes):
        for s in (-sd, sd):
            c = torch.zeros(1, model.num_components, dtype=model.mean.dtype)
            c[0, k] = s
            shapes.append((f"mode {k + 1}: {s:+.0f} sd", model(c)[0]))
    r = 0.5 * float((model.mean.max(0).values - model.mean.min(0).values).max()) * 1.1
    for j, (title, x) in enumerate(shapes):
        for i, view in enumerate(("frontal", "profile")):
            ax = fig.add_subplot(2, cols, 1 + j + i * cols)
            draw_mesh(ax, x, model.faces, view=view, radius=r)
            if i == 0:
                ax.set_title(title, fontsize=9)
    return _save(fig, path)


def plot_curves(path, curves: dict, xlabel: str = "number of components", title: str = "") -> Path:
    """Line plots: ``curves = {panel title: (x, y, ylabel)}``, one panel each."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.4), dpi=90, squeeze=False)
    for ax, (name, (x, y, ylabel)) in zip(axes[0], curves.items()):
        ax.plot(np.asarray(x), np.asarray(y), "o-", ms=3)
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_error_map(path, vertices, faces, errors, title: str = "per-vertex error (mm)",
                   vmax: Optional[float] = None) -> Path:
    """Heat map of ``errors (N,)`` on a shape (NaN: grey), frontal and profile, with a colour bar."""
    plt = _plt()
    import matplotlib.cm as cm
    from matplotlib.colors import Normalize

    e = np.asarray(torch.as_tensor(errors).detach().cpu(), dtype=float)
    hi = vmax if vmax is not None else float(np.nanpercentile(e, 98)) if np.isfinite(e).any() else 1.0
    fig = plt.figure(figsize=(8.5, 4.2), dpi=90)
    for i, view in enumerate(("frontal", "profile")):
        ax = fig.add_subplot(1, 2, 1 + i)
        draw_mesh(ax, vertices, faces, values=e, view=view, vmin=0.0, vmax=hi)
    sm = cm.ScalarMappable(norm=Normalize(0, hi), cmap="jet")
    fig.colorbar(sm, ax=fig.axes, shrink=0.7, label="mm")
    fig.suptitle(title)
    return _save(fig, path)
