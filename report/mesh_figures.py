"""The report's mesh-half pictures: every object drawn with its grasps, and the objects without.

:func:`objects_section` is the section "Objects and their grasps" of ``graspforge report``
(:mod:`graspforge.report.html` adds it after the run summary when the run wrote ``objects``):

- a grid of small multiples, one tile per object (the first :data:`MAX_TILES` by
  ``object_id``; the page says how many are left out), each the prepared mesh rendered with
  the project's own ray caster (:func:`render`: embree through
  :func:`graspforge.stages.common.geometry.cast_first`, one ray per pixel, no Python loop over
  pixels) and a deterministic sample of its grasps (:func:`grasp_sample`) drawn as jaw
  segments (:func:`jaw_segments`) coloured by PFC (``robustness``); when the run has a
  ``grasp_sim`` dataset (columns ``grasp_id``, ``success``, ``failure_mode``) each drawn grasp
  also gets a mark at its centre for the simulated outcome;
- the table of objects without grasps, or with few, with ``status`` and ``reason`` from
  ``grasp_coverage`` (METHODS A2).

Documented choices
------------------
- View: orthographic, looking at the object from :data:`VIEW_FROM` (object frame, +z up: front
  right, above, a 3/4 view), so silhouettes have their true projected area and every tile is
  scaled to its own object (a scale bar in each tile gives the size). Orthographic rather than
  pinhole so that one pixel is the same length everywhere in a tile.
- Shading: Lambert from the hit face normal (flat per triangle), ``AMBIENT + (1 − AMBIENT) ·
  max(0, n·l)`` with the light from :data:`LIGHT_FROM` (upper left of the viewer); a face seen
  from behind (an open mesh) is shaded as if its normal faced the camera.
- Grasp sample: per object the :data:`GRASPS_PER_TILE` grasps with the smallest ``grasp_id``.
  A ``grasp_id`` is a 63-bit hash of (object, origin, sample index), so this is a fixed,
  order-free sample, unrelated to PFC or to the order the sampler found them in.
- A grasp both of whose contacts lie behind the first surface seen at their pixels (more than
  :data:`OCCLUSION_PX` pixels deeper) is drawn thin and faint: it is on the far side.
- Bytes: the grid is one 256-colour PNG (:func:`graspforge.report.html._palette_png`, at most
  about 150 kB), rendered at :data:`TILE_PX` pixels a tile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["VIEW_FROM", "UP", "LIGHT_FROM", "AMBIENT", "OrthoCamera", "Render", "fit_camera", "render",
           "shaded_rgb", "jaw_segments", "grasp_sample", "objects_section"]

#: Direction from the object toward the camera, object frame (front right, above: a 3/4 view).
VIEW_FROM = np.array([1.0, -1.0, 0.8]) / np.linalg.norm([1.0, -1.0, 0.8])
#: World up: image up is the part of +z perpendicular to the view direction.
UP = np.array([0.0, 0.0, 1.0])
#: Direction toward the light, object frame (upper left of the viewer).
LIGHT_FROM = np.array([0.3, -0.8, 1.0]) / np.linalg.norm([0.3, -0.8, 1.0])
AMBIENT = 0.25
TILE_PX = 200
MAX_TILES = 24
TILE_COLUMNS = 4
GRASPS_PER_TILE = 40
OCCLUSION_PX = 2.0
MAX_TABLE_ROWS = 50
_SURFACE = np.array([0.80, 0.82, 0.86])  # albedo of the rendered mesh: a light blue-grey
_NO_PFC = "#bdbdbd"
_SUCCESS, _FAILURE = "#2ca02c", "#d62728"
_STATUS_ORDER = ("none", "few", "user only", "not counted")
_SHORT_QUERY = ("SELECT object_id, status, n_grasps, reason FROM grasp_coverage "
                "WHERE status <> 'covered' ORDER BY object_id")


# --- camera and ray casting -----------------------------------------------------------------

@dataclass(frozen=True)
class OrthoCamera:
    """An orthographic camera: image x along ``right``, image y down (against ``up``).

    Pixel ``(row i, column j)`` has its centre at image coordinates ``(x, y) = (j, i)``; the
    image centre ``((width − 1) / 2, (height − 1) / 2)`` looks at ``center``. Rays run along
    ``forward`` (``−view_from``), starting ``back_off`` metres in front of ``center``.
    """

    center: np.ndarray
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    pixel_m: float
    width: int
    height: int
    back_off: float

    def project(self, points) -> np.ndarray:
        """``(N, 3)`` image ``x``, ``y`` (pixels) and depth (m along ``forward`` from ``center``)."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.center
        x = q @ self.right / self.pixel_m + 0.5 * (self.width - 1)
        y = 0.5 * (self.height - 1) - q @ self.up / self.pixel_m
        return np.stack([x, y, q @ self.forward], axis=1)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """One ray per pixel centre, row-major: origins ``(H·W, 3)`` and the unit direction (3,)."""
        x = (np.arange(self.width, dtype=np.float64) - 0.5 * (self.width - 1)) * self.pixel_m
        y = (0.5 * (self.height - 1) - np.arange(self.height, dtype=np.float64)) * self.pixel_m
        o = (self.center - self.back_off * self.forward
             + x[None, :, None] * self.right + y[:, None, None] * self.up)
        return o.reshape(-1, 3), self.forward


def _basis(view_from, up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = -np.asarray(view_from, dtype=np.float64)
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(r) < 1e-9:  # looking straight along up: any perpendicular will do
        r = np.cross(f, [0.0, 1.0, 0.0])
    r = r / np.linalg.norm(r)
    return r, np.cross(r, f), f


def fit_camera(vertices, *, view_from=VIEW_FROM, up=UP, size_px: int = TILE_PX,
               margin: float = 0.06) -> OrthoCamera:
    """The square orthographic camera that frames ``vertices`` seen from ``view_from``.

    The larger of the two projected extents fills ``1 / (1 + 2·margin)`` of the image side.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    r, u, f = _basis(view_from, up)
    a, b, d = v @ r, v @ u, v @ f
    span = max(float(np.ptp(a)), float(np.ptp(b))) if len(v) else 0.0
    span = span if span > 0 else 1e-3
    center = r * 0.5 * (a.min() + a.max()) + u * 0.5 * (b.min() + b.max()) + f * 0.5 * (d.min() + d.max())
    depth_half = 0.5 * float(np.ptp(d)) if len(v) else 0.0
    return OrthoCamera(center=center, right=r, up=u, forward=f, pixel_m=span * (1 + 2 * margin) / size_px,
                       width=int(size_px), height=int(size_px), back_off=depth_half + span)


@dataclass(frozen=True)
class Render:
    """What :func:`render` sees through each pixel (all ``(H, W)``).

    Attributes
    ----------
    shade : float64
        Lambert shade in ``[AMBIENT, 1]``; NaN where the ray misses.
    depth : float64
        Depth of the first hit along the camera's ``forward`` from its ``center``, m; NaN miss.
    tri : int64
        Hit triangle; −1 for a miss.
    """

    shade: np.ndarray
    depth: np.ndarray
    tri: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.tri >= 0


def render(mesh, cam: OrthoCamera, *, light_from=LIGHT_FROM, ambient: float = AMBIENT) -> Render:
    """Cast one ray per pixel of ``cam`` at ``mesh`` (embree) and Lambert-shade the hits."""
    from graspforge.stages.common.geometry import cast_first, intersector

    origins, d = cam.rays()
    dirs = np.broadcast_to(d, origins.shape)
    tri, t, nrm = cast_first(intersector(mesh), origins, dirs)
    hit = tri >= 0
    # a face seen from behind (open meshes) is lit as if it faced the camera
    nrm = np.where((nrm @ cam.forward > 0)[:, None], -nrm, nrm)
    light = np.asarray(light_from, dtype=np.float64)
    light = light / np.linalg.norm(light)
    shade = np.where(hit, ambient + (1.0 - ambient) * np.clip(np.nan_to_num(nrm @ light), 0.0, 1.0), np.nan)
    depth = np.where(hit, t - cam.back_off, np.nan)
    shape = (cam.height, cam.width)
    return Render(shade=shade.reshape(shape), depth=depth.reshape(shape), tri=tri.reshape(shape))


def shaded_rgb(r: Render, albedo=_SURFACE) -> np.ndarray:
    """float (H, W, 3) in [0, 1]: the shaded surface on a white background."""
    s = np.nan_to_num(r.shade, nan=1.0)[..., None]
    rgb = s * np.asarray(albedo, dtype=np.float64)
    return np.where(r.mask[..., None], rgb, 1.0)


def occluded(cam: OrthoCamera, r: Render, points, tol_px: float = OCCLUSION_PX) -> np.ndarray:
    """bool (N,): does the first surface seen at each point's pixel lie in front of it by more
    than ``tol_px`` pixels' length? (A point on the visible surface is not occluded.)"""
    p = cam.project(points)
    j = np.clip(np.rint(p[:, 0]).astype(np.int64), 0, cam.width - 1)
    i = np.clip(np.rint(p[:, 1]).astype(np.int64), 0, cam.height - 1)
    z = r.depth[i, j]
    return np.isfinite(z) & (p[:, 2] > z + tol_px * cam.pixel_m)


def jaw_segments(cam: OrthoCamera, c1, c2, tick_px: float = 4.0) -> np.ndarray:
    """Image segments of grasps, ``(N, 3, 2, 2)``: the c1–c2 line and, at each contact, a jaw
    tick ``2·tick_px`` long across the projected closing axis (``[[x0, y0], [x1, y1]]`` each).
    A grasp whose axis points at the camera gets horizontal ticks."""
    p1 = cam.project(c1)[:, :2]
    p2 = cam.project(c2)[:, :2]
    d = p2 - p1
    n = np.linalg.norm(d, axis=1, keepdims=True)
    unit = np.where(n > 1e-9, d / np.where(n > 1e-9, n, 1.0), np.array([[0.0, 1.0]]))
    perp = tick_px * np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    return np.stack([np.stack([p1, p2], axis=1),
                     np.stack([p1 - perp, p1 + perp], axis=1),
                     np.stack([p2 - perp, p2 + perp], axis=1)], axis=1)


def grasp_sample(grasps, per_object: int = GRASPS_PER_TILE):
    """The grasps each object's tile draws: its ``per_object`` smallest ``grasp_id``\\ s.

    ``grasp_id`` is a hash, so this is a fixed sample that does not depend on the row order
    of ``grasps`` (a pandas DataFrame with ``object_id`` and ``grasp_id``); rows come back
    sorted by (object_id, grasp_id).
    """
    g = grasps.sort_values(["object_id", "grasp_id"], kind="mergesort")
    return g.groupby("object_id", sort=True).head(per_object).reset_index(drop=True)


def _nice_length(span_m: float) -> float:
    """A 1, 2 or 5 × 10^k length of at most a quarter of ``span_m``."""
    target = max(span_m / 4.0, 1e-6)
    k = math.floor(math.log10(target))
    for m in (5, 2, 1):
        if m * 10 ** k <= target:
            return m * 10 ** k
    return 10 ** k


def _length_text(m: float) -> str:
    return f"{m * 100:g} cm" if m >= 0.01 else f"{m * 1000:g} mm"


# --- reading the run -----------------------------------------------------------------------

def object_meshes(run, ids: list[str]) -> dict[str, Any]:
    """The prepared meshes of ``ids`` from the store's unit cache, decoded by the ``objects``
    stage's ``load``: the units of the run's ``objects`` version are those the runner recorded
    when it assembled that version (``cache/_assembled``). Objects whose unit is gone are left
    out."""
    from graspforge.pipeline.registry import stages
    from graspforge.pipeline.runner import committed_units

    keys = committed_units(run.store, "objects", (run.outputs.get("objects") or {}).get("version"))
    load = stages()["objects"].load
    out = {}
    for oid in ids:
        if oid in keys:
            try:
                out[oid] = load(None, run.store.read_unit_arrays("objects", keys[oid]))
            except (OSError, KeyError, ValueError):
                continue
    return out


def _vec(col) -> np.ndarray:
    return np.stack([np.asarray(v, dtype=np.float64) for v in col]) if len(col) else np.zeros((0, 3))


def _grasp_sim(run, ids: list[str]):
    """``grasp_sim`` rows of ``ids`` (grasp_id, object_id, success, failure_mode), or None."""
    if not run.has("grasp_sim"):
        return None
    cols = ["grasp_id", "object_id", "success", "failure_mode"]
    try:
        sim = run.rows("grasp_sim", [("object_id", "in", ids)], cols)
    except Exception:  # an older or newer layout: read it whole and keep what is there
        sim = run.table("grasp_sim")
        sim = sim[sim["object_id"].isin(ids)] if sim is not None and "object_id" in sim else None
    if sim is None or "grasp_id" not in sim or "success" not in sim:
        return None
    return sim


# --- the section ---------------------------------------------------------------------------

def objects_section(run) -> str:
    """The HTML of the section "Objects and their grasps" (see the module docs)."""
    from graspforge.report.html import _absent

    objs = run.table("objects")
    if objs is None:
        return _absent("Objects (objects)")
    if objs.empty:
        return '<p class="absent">The objects dataset has no rows.</p>'
    ids_all = sorted(str(i) for i in objs["object_id"])
    source = dict(zip(objs["object_id"].astype(str), objs["source"].astype(str))) if "source" in objs else {}
    cov = run.table("grasp_coverage")
    if cov is not None and len(cov):
        counts = {str(o): int(n) for o, n in zip(cov["object_id"], cov["n_grasps"])}
    elif run.has("grasps"):
        counts = run.rows("grasps", columns=["object_id"])["object_id"].astype(str).value_counts().to_dict()
    else:
        counts = {}
    shown = ids_all[:MAX_TILES]
    out = []
    n_grasps_total = sum(counts.values())
    out.append(f"<p>{len(ids_all)} object{'s' if len(ids_all) != 1 else ''}, {n_grasps_total} grasp"
               f"{'s' if n_grasps_total != 1 else ''}"
               + ("" if run.has("grasps") else " (no grasps dataset in this run)") + ". "
               + (f"All {len(ids_all)} are drawn." if len(shown) == len(ids_all) else
                  f"The first {len(shown)} by object_id are drawn; {len(ids_all) - len(shown)} are left out "
                  "(<code>graspforge query \"SELECT * FROM objects ORDER BY object_id\"</code> lists them).")
               + "</p>")
    out.append('<div id="objects-grid">' + _grid(run, shown, counts, cov) + "</div>")
    out.append("<h3>Objects without grasps, or with few</h3>")
    out.append('<div id="objects-without-grasps">' + _short_table(run, ids_all, counts, cov, source) + "</div>")
    return "".join(out)


def _short_table(run, ids_all, counts, cov, source) -> str:
    from graspforge.report.html import _e, _table

    min_grasps = run.param(50, ("grasp_coverage", "min_grasps"))
    if cov is None:
        short = [o for o in ids_all if counts.get(o, 0) == 0]
        head = ('<p class="note">No <code>grasp_coverage</code> dataset in this run: the objects without '
                "any grasp are listed, without a reason (run the <code>grasp_coverage</code> stage for "
                "one).</p>")
        if not short:
            return head + "<p>Every object has at least one grasp.</p>"
        rows = [[o, source.get(o, "–"), "none", 0, "–"] for o in short]
    else:
        rank = {s: i for i, s in enumerate(_STATUS_ORDER)}
        recs = [r for r in cov.to_dict("records") if r.get("status") != "covered"]
        recs.sort(key=lambda r: (rank.get(r.get("status"), len(rank)), str(r.get("object_id"))))
        head = (f'<p class="note">From <code>grasp_coverage</code>: status <em>none</em> (no sampled '
                f"grasp), <em>few</em> (fewer than {_e(min_grasps)}), <em>user only</em> or <em>not "
                "counted</em>; the reason names the sampler's test that removed most candidates.</p>")
        if not recs:
            return head + f"<p>Every object has at least {_e(min_grasps)} sampled grasps (status covered).</p>"
        rows = [[r["object_id"], r.get("source", "–"), r.get("status", "–"), int(r.get("n_grasps") or 0),
                 r.get("reason") or "–"] for r in recs]
    out = head + _table(["object", "source", "status", "grasps", "reason"], rows[:MAX_TABLE_ROWS],
                        num_cols={3})
    if len(rows) > MAX_TABLE_ROWS:
        store = run.manifest.get("store", str(run.store.root))
        out += (f'<p class="note">… {len(rows) - MAX_TABLE_ROWS} more: <code>graspforge query --store '
                f'{_e(store)} "{_e(_SHORT_QUERY)}"</code></p>')
    return out


def _grid(run, shown: list[str], counts: dict, cov) -> str:
    from matplotlib import colormaps, patheffects
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    from graspforge.report.html import _img, _new_figure

    meshes = object_meshes(run, shown)
    grasps = (run.rows("grasps", [("object_id", "in", shown)], ["grasp_id", "object_id", "center", "c1", "c2"])
              if run.has("grasps") else None)
    rob = (run.rows("robustness", [("object_id", "in", shown)], ["grasp_id", "object_id", "pfc"])
           if run.has("robustness") else None)
    sim = _grasp_sim(run, shown)
    pfc = {} if rob is None else dict(zip(rob["grasp_id"].astype(np.int64), rob["pfc"].astype(float)))
    med = {} if rob is None else rob.groupby("object_id")["pfc"].median().to_dict()
    ok = {} if sim is None else {int(g): bool(s) for g, s in zip(sim["grasp_id"], sim["success"])
                                 if s is not None and s == s}
    sim_rate = {} if sim is None else {o: (sum(v is not None and v == v and bool(v) for v in s["success"]), len(s))
                                       for o, s in sim.groupby("object_id")}
    status = {} if cov is None else dict(zip(cov["object_id"].astype(str), cov["status"].astype(str)))
    sample = grasp_sample(grasps) if grasps is not None and len(grasps) else None

    ncols = min(TILE_COLUMNS, len(shown))
    nrows = math.ceil(len(shown) / ncols)
    fig = _new_figure(2.05 * ncols, 2.45 * nrows + 0.75)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    norm, cmap = Normalize(0.0, 1.0), colormaps["viridis"]
    halo = [patheffects.withStroke(linewidth=2.6, foreground="black")]
    n_drawn = n_hidden = 0
    for k, ax in enumerate(axes.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if k >= len(shown):
            ax.set_axis_off()
            continue
        oid = shown[k]
        n = int(counts.get(oid, 0))
        st = status.get(oid, "covered" if n else "none")
        title = f"{oid}\n{n} grasp{'s' if n != 1 else ''}" + ("" if st == "covered" else f" ({st})")
        if oid in med:
            title += f" · median PFC {med[oid]:.2f}"
        if oid in sim_rate:
            title += f"\nsim: {sim_rate[oid][0]}/{sim_rate[oid][1]} succeed"
        ax.set_title(title, fontsize=7, loc="left", color="black" if st == "covered" else "#a00000")
        mesh = meshes.get(oid)
        if mesh is None:
            ax.text(0.5, 0.5, "mesh not in the\nstore's unit cache", ha="center", va="center", fontsize=7,
                    transform=ax.transAxes, color="#777777")
            continue
        cam = fit_camera(mesh.vertices)
        r = render(mesh, cam)
        ax.imshow(shaded_rgb(r), extent=(-0.5, cam.width - 0.5, cam.height - 0.5, -0.5),
                  interpolation="antialiased")
        bar = _nice_length(cam.pixel_m * cam.width)
        x0, y0 = 6.0, cam.height - 8.0
        ax.plot([x0, x0 + bar / cam.pixel_m], [y0, y0], color="black", lw=1.5, solid_capstyle="butt")
        ax.text(x0, y0 - 4, _length_text(bar), fontsize=6, va="bottom", ha="left")
        g = None if sample is None else sample[sample["object_id"] == oid]
        if g is not None and len(g):
            c1, c2, ctr = _vec(g["c1"]), _vec(g["c2"]), _vec(g["center"])
            gid = g["grasp_id"].to_numpy(dtype=np.int64)
            vals = np.array([pfc.get(int(i), np.nan) for i in gid])
            colors = np.array([cmap(norm(v)) if np.isfinite(v) else (0.741, 0.741, 0.741, 1.0) for v in vals])
            hidden = occluded(cam, r, c1) & occluded(cam, r, c2)
            segs = jaw_segments(cam, c1, c2)
            n_drawn += len(g)
            n_hidden += int(hidden.sum())
            if hidden.any():
                ax.add_collection(LineCollection(segs[hidden].reshape(-1, 2, 2),
                                                 colors=np.repeat(colors[hidden], 3, axis=0), linewidths=0.7,
                                                 alpha=0.45, zorder=2))
            if (~hidden).any():
                lc = LineCollection(segs[~hidden].reshape(-1, 2, 2), colors=np.repeat(colors[~hidden], 3, axis=0),
                                    linewidths=1.3, zorder=3)
                lc.set_path_effects(halo)
                ax.add_collection(lc)
            if ok:
                pc = cam.project(ctr)
                s = np.array([ok.get(int(i)) for i in gid], dtype=object)
                for val, mk, col in ((True, "o", _SUCCESS), (False, "X", _FAILURE)):
                    m = np.array([v is val for v in s])
                    if m.any():
                        ax.scatter(pc[m, 0], pc[m, 1], s=14, marker=mk, c=col, edgecolors="black",
                                   linewidths=0.5, zorder=4)
        ax.set_xlim(-0.5, cam.width - 0.5)
        ax.set_ylim(cam.height - 0.5, -0.5)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, location="bottom", fraction=0.25 / (nrows + 1),
                 pad=0.01, aspect=50, label="PFC of the grasp (robustness; grey: no PFC)")
    if ok:
        marks = [Line2D([], [], ls="none", marker=mk, mfc=col, mec="black", label=f"simulated: {what}")
                 for mk, col, what in (("o", _SUCCESS, "success"), ("X", _FAILURE, "failure"))]
        fig.legend(handles=marks, loc="outside upper center", ncols=2, fontsize=7.5, frameon=False)
    view = ", ".join(f"{c:+.2f}" for c in VIEW_FROM)
    light = ", ".join(f"{c:+.2f}" for c in LIGHT_FROM)
    caption = (
        f"Each object's prepared mesh (object frame, +z up), rendered orthographically with the project's "
        f"embree ray caster, {TILE_PX}×{TILE_PX} rays, seen from the direction ({view}) (front right, above); "
        f"flat Lambert shading, light from ({light}), ambient {AMBIENT:g}; each tile has its own scale (the "
        f"bar). Up to {GRASPS_PER_TILE} grasps per object, those with the smallest grasp_id (a hash: a fixed "
        "sample, unrelated to PFC), each as the c1–c2 segment with a tick at each contact, coloured by its PFC "
        "(viridis, 0 to 1; grey where the run has no PFC). Thin faint segments: both contacts are hidden "
        f"behind the surface from this view ({n_hidden} of {n_drawn} drawn)."
        + (" The dot at a grasp's centre is its simulated outcome (grasp_sim): green circle success, red "
           "cross failure; no mark: not simulated." if ok else
           " No grasp_sim dataset in this run: no simulated outcomes." if sim is None else "")
        + " Titles: the object's grasps (in red with its coverage status when that is not covered), "
          "the median PFC over all of them" + (", and how many of its simulated grasps succeed." if ok else "."))
    alt = (f"Grid of {len(shown)} shaded renderings of objects with up to {GRASPS_PER_TILE} grasps each drawn "
           "as jaw segments coloured by PFC")
    return _img(fig, "mesh_objects", alt, caption, palette=True)
