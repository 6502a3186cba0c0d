"""PNG pictures of a rig: handle regions, reconstruction error, error per pose.

Rendered off-screen with matplotlib's Agg canvas (no display, no OpenGL):
the mesh is projected orthographically, its triangles are sorted back to
front (painter's algorithm) and drawn flat-shaded by a head light,

.. math:: c_t = k_t \\, c_t^0, \\qquad k_t = 0.45 + 0.55 \\, |n_t \\cdot e|,

with ``n_t`` the unit normal of triangle ``t`` and ``e`` the viewing
direction. Shading scales a colour and keeps its chromaticity
``(r, g, b) / (r + g + b)``, so a region stays recognisable at every
brightness.

Views: "side" looks along the horizontal axis in which the rest mesh is
thinnest (for the animals here: their flank), "front" along the other
horizontal axis; ``y`` is up (the OBJ convention).

Pictures:

``regions.png`` (:func:`regions_picture`)
    Every vertex coloured by its dominant handle :math:`\\arg\\max_h w_{ih}`,
    each handle's number at its centre :math:`\\sum_i w_{ih} v_i / \\sum_i w_{ih}`.
``error.png`` (:func:`error_picture`)
    Per-vertex reconstruction error, the largest over poses of the distance
    between the pose and its reconstruction, in the units of E_RMS
    (thousandths of half the rest bounding-box diagonal, after
    :func:`hsis_nlp.metrics.normalise`), with a colour bar.
``per_pose.png`` (:func:`per_pose_picture`)
    E_RMS of each pose, and the overall E_RMS.

Each file is written atomically (:func:`hsis_nlp.output.atomic_open`).
"""

from pathlib import Path

import numpy as np

from .errors import HsisError, RigError
from .metrics import evaluate, vertex_distances
from .output import atomic_open
from .stages.per_vertex import vertex_normals

#: units of E_RMS and of every distance shown
UNIT = "thousandths of half the rest bounding-box diagonal"

#: file names written by :func:`write_pictures`
NAMES = ("regions.png", "error.png", "per_pose.png")

_BACKGROUND = "white"
_DPI = 100
_CHUNK = 3_000_000


def _matplotlib():
    """Import matplotlib with the Agg canvas only (never a display)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - matplotlib is a dependency
        raise HsisError(
            f"pictures need matplotlib ({err}); install it with `pip install matplotlib` "
            "or pass --no-pictures"
        ) from err
    return Figure, FigureCanvasAgg


def _chromaticity(rgb):
    rgb = np.asarray(rgb, dtype=float)
    return rgb / np.maximum(rgb.sum(axis=-1, keepdims=True), 1e-12)


def palette(n):
    """``n`` distinct colours for handle regions, strongest first.

    Parameters
    ----------
    n : int

    Returns
    -------
    (n, 3) float array
        RGB in [0, 1]: matplotlib's ``tab20`` (dark shades first), ``tab20b``,
        ``tab20c`` and then hues around the colour wheel, each taken only if
        its chromaticity :math:`(r, g, b) / (r + g + b)` is at least 0.035
        from every colour taken before (greys are left out): shading scales
        a colour, so no two regions can shade into each other's colour.
        Beyond the colours that pass (more than 60), golden-angle hues
        follow without the test.
    """
    import colorsys

    from matplotlib import colormaps

    cand = []
    t20 = colormaps["tab20"].colors
    cand += [t20[i] for i in range(0, 20, 2)] + [t20[i] for i in range(1, 20, 2)]
    for name in ("tab20b", "tab20c"):
        cols = colormaps[name].colors
        cand += [cols[4 * g + s] for s in (0, 2, 1, 3) for g in range(5)]
    for sat in (0.9, 0.6, 0.4):
        cand += [colorsys.hsv_to_rgb(k / 24, sat, 0.85) for k in range(24)]
    out = []
    for c in cand:
        if len(out) == n:
            break
        c = np.asarray(c, dtype=float)
        if c.max() - c.min() < 0.08:  # grey: reads as "no region"
            continue
        if out and np.linalg.norm(_chromaticity(np.array(out)) - _chromaticity(c),
                                  axis=1).min() < 0.035:
            continue
        out.append(c)
    k = 0
    while len(out) < n:
        out.append(np.asarray(colorsys.hsv_to_rgb((0.61803398875 * k) % 1.0, 0.75, 0.8)))
        k += 1
    return np.asarray(out[:n], dtype=float).reshape(n, 3)


#: camera turned from the exact side / front view: azimuth about the vertical axis and
#: elevation, in degrees, so that limbs hidden behind others show
AZIMUTH = 25.0
ELEVATION = 12.0


def views(rest, azimuth=AZIMUTH, elevation=ELEVATION):
    """The two cameras of :mod:`hsis_nlp.pictures`.

    Parameters
    ----------
    rest : (N, 3) float array
    azimuth, elevation : float
        Degrees the camera is turned from the exact side and front views,
        towards the front (side view) or the side (front view), and upwards.

    Returns
    -------
    list of (str, (3, 3) float array)
        ``(name, R)``, the rows of ``R`` being the world directions of the
        screen's right, its up and the way to the viewer (a rotation, so no
        view is mirrored): ``side`` first (looking along the horizontal axis
        in which the mesh is thinnest), then ``front``; ``y`` is up.
    """
    ext = rest.max(axis=0) - rest.min(axis=0)
    long_axis = 2 if ext[0] <= ext[2] else 0
    e_long = np.eye(3)[long_axis]
    up = np.eye(3)[1]
    a, e = np.radians(azimuth), np.radians(elevation)
    out = []
    for name, right in (("side", e_long), ("front", np.cross(up, e_long))):
        toward = np.cross(right, up)
        t2 = np.cos(e) * (np.cos(a) * toward + np.sin(a) * right) + np.sin(e) * up
        r2 = np.cos(a) * right - np.sin(a) * toward
        out.append((name, np.array([r2, np.cross(t2, r2), t2])))
    return out


def _check_mesh(rest, faces):
    rest = np.asarray(rest, dtype=float)
    faces = np.asarray(faces)
    if rest.ndim != 2 or rest.shape[1] != 3 or rest.shape[0] == 0:
        raise HsisError(f"rest: expected an (N, 3) array of positions, got shape {rest.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0 or faces.dtype.kind not in "iu":
        raise HsisError(f"faces: expected an (F, 3) integer triangle array, got shape "
                        f"{faces.shape} and dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= rest.shape[0]:
        raise HsisError(f"faces: indices must be in 0..{rest.shape[0] - 1}, "
                        f"got {faces.min()}..{faces.max()}")
    return rest, faces.astype(np.int64)


def _raster(scr, depth, faces, shape):
    """Z-buffer rasterisation of triangles.

    Parameters
    ----------
    scr : (N, 2) float array
        Vertex positions in pixels (column, row), pixel centres at ``k + 0.5``.
    depth : (N,) float array
        Vertex depth, larger is nearer the viewer.
    faces : (F, 3) int array
    shape : (int, int)
        Image rows and columns.

    Returns
    -------
    tri : (rows, cols) int array
        Front-most triangle at each pixel, -1 for background.
    bary : (rows, cols, 3) float array
        Barycentric coordinates of the pixel centre in that triangle.
    """
    rows, cols = shape
    tri_id = np.full(rows * cols, -1, dtype=np.int64)
    l1_buf = np.zeros(rows * cols)
    l2_buf = np.zeros(rows * cols)
    zbuf = np.full(rows * cols, -np.inf)
    P = scr[faces]  # (F, 3, 2)
    lo = np.clip(np.floor(P.min(axis=1) - 0.5).astype(np.int64), 0, [cols - 1, rows - 1])
    hi = np.clip(np.ceil(P.max(axis=1) - 0.5).astype(np.int64), 0, [cols - 1, rows - 1])
    bw = hi[:, 0] - lo[:, 0] + 1
    bh = hi[:, 1] - lo[:, 1] + 1
    lo32 = lo.astype(np.float32)
    a, b, d = P[:, 0], P[:, 1], P[:, 2]
    area = (b[:, 0] - a[:, 0]) * (d[:, 1] - a[:, 1]) - (d[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(area) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, area, 1.0), 0.0)
    # barycentrics and depth are affine in the pixel position: l = A x + B y + C
    A1, B1 = (d[:, 1] - a[:, 1]) * inv, -(d[:, 0] - a[:, 0]) * inv
    C1 = -(A1 * a[:, 0] + B1 * a[:, 1])
    A2, B2 = -(b[:, 1] - a[:, 1]) * inv, (b[:, 0] - a[:, 0]) * inv
    C2 = -(A2 * a[:, 0] + B2 * a[:, 1])
    z0, z1, z2 = depth[faces[:, 0]], depth[faces[:, 1]], depth[faces[:, 2]]
    Az, Bz = A1 * (z1 - z0) + A2 * (z2 - z0), B1 * (z1 - z0) + B2 * (z2 - z0)
    Cz = z0 + C1 * (z1 - z0) + C2 * (z2 - z0)
    # float32 is ample for pixel positions and halves the memory traffic
    A1, B1, C1, A2, B2, C2 = (c.astype(np.float32) for c in (A1, B1, C1, A2, B2, C2))
    # triangles are done in (n, bh, bw) blocks of one size, each bounding box
    # padded up to the next of the sizes 1, 2, 3, 4, 6, 8, 12, 16 ... (few blocks)
    sizes = np.unique(np.concatenate([[1], np.round(2.0 ** np.arange(0, 16, 0.5))]))
    sizes = sizes.astype(np.int64)
    bw = sizes[np.searchsorted(sizes, bw)]
    bh = sizes[np.searchsorted(sizes, bh)]
    key = np.where(ok, bh * (sizes[-1] + 1) + bw, -1)
    order = np.argsort(key, kind="stable")
    order = order[key[order] >= 0]
    ks = key[order]
    cuts = np.flatnonzero(np.diff(ks)) + 1
    groups = np.split(order, cuts)
    # within a group, at most _CHUNK candidate pixels at a time
    for g in groups:
        h_, w_ = int(bh[g[0]]), int(bw[g[0]])
        step = max(1, _CHUNK // (h_ * w_))
        ys = np.arange(h_, dtype=np.float32)[None, :, None] + np.float32(0.5)
        xs = np.arange(w_, dtype=np.float32)[None, None, :] + np.float32(0.5)
        for k in range(0, g.size, step):
            t = g[k:k + step]
            x = lo32[t, 0][:, None, None] + xs
            y = lo32[t, 1][:, None, None] + ys
            s1 = A1[t, None, None] * x + B1[t, None, None] * y + C1[t, None, None]
            s2 = A2[t, None, None] * x + B2[t, None, None] * y + C2[t, None, None]
            inside = (s1 >= -1e-6) & (s2 >= -1e-6) & (s1 + s2 <= 1 + 1e-6)
            inside &= (x < cols) & (y < rows)
            n_, r_, c_ = np.nonzero(inside)
            if n_.size == 0:
                continue
            tt = t[n_]
            px = lo[tt, 0] + c_
            py = lo[tt, 1] + r_
            z = Az[tt] * (px + 0.5) + Bz[tt] * (py + 0.5) + Cz[tt]
            pix = py * cols + px
            np.maximum.at(zbuf, pix, z)
            win = z >= zbuf[pix]
            pix = pix[win]
            tri_id[pix] = tt[win]
            l1_buf[pix] = s1[n_[win], r_[win], c_[win]]
            l2_buf[pix] = s2[n_[win], r_[win], c_[win]]
    bary = np.column_stack([1.0 - l1_buf - l2_buf, l1_buf, l2_buf])
    return tri_id.reshape(rows, cols), bary.reshape(rows, cols, 3)


class _View:
    """One rendered view: which triangle and where in it, per pixel.

    Attributes
    ----------
    name : str
    tri : (rows, cols) int array
        Front-most triangle, -1 for background.
    bary : (rows, cols, 3) float array
    shade : (rows, cols) float array
        Head-light factor :math:`0.45 + 0.55 |n \\cdot e|` of the
        interpolated vertex normal.
    scr : (N, 2) float array
        Vertex positions in output pixels.
    """

    def __init__(self, rest, faces, normals, view, scale, rows, ss=2):
        self.name, rot = view
        u, v, depth = (rest @ rot.T).T
        lo_u, hi_u, lo_v, hi_v = u.min(), u.max(), v.min(), v.max()
        cols = int(np.ceil((hi_u - lo_u) * scale)) + 8
        self.shape = (rows, cols)
        top = 0.5 * (rows - (hi_v - lo_v) * scale)  # centred vertically
        self.scr = np.column_stack([(u - lo_u) * scale + 4, (hi_v - v) * scale + top])
        R, C = rows * ss, cols * ss
        tri, bary = _raster(self.scr * ss, depth, faces, (R, C))
        n_dot = np.abs(normals @ rot[2])
        fg = tri >= 0
        shade = np.ones((R, C))
        ft = tri[fg]
        shade[fg] = 0.45 + 0.55 * np.einsum("kc,kc->k", bary[fg], n_dot[faces[ft]])
        self.ss = ss
        self.tri, self.bary, self.shade = tri, bary, shade
        self.fg = fg

    def image(self, rgb):
        """Downsampled RGBA image from per-supersample colours.

        Parameters
        ----------
        rgb : (R, C, 3) float array
            Unshaded colour of every supersample (ignored on background).

        Returns
        -------
        (rows, cols, 4) float32 array
            Shaded colours, alpha 0 on background; the ``ss x ss``
            supersamples of each pixel averaged.
        """
        ss = self.ss
        rows, cols = self.shape
        full = np.empty((rows * ss, cols * ss, 4), dtype=np.float32)
        full[..., 3] = self.fg
        np.multiply(rgb, (self.shade * self.fg)[..., None], out=full[..., :3])
        np.clip(full[..., :3], 0.0, 1.0, out=full[..., :3])
        img = np.zeros((rows, cols, 4), dtype=np.float32)
        for i in range(ss):
            for j in range(ss):
                img += full[i::ss, j::ss]
        img /= ss * ss
        a = img[..., 3:]
        img[..., :3] = np.where(a > 0, img[..., :3] / np.where(a > 0, a, 1.0), 1.0)
        return img

    def corner(self, faces):
        """(R, C) int array: the nearest corner vertex of every supersample (-1 background)."""
        k = np.argmax(self.bary, axis=2)
        out = np.full(self.tri.shape, -1, dtype=np.int64)
        out[self.fg] = faces[self.tri[self.fg], k[self.fg]]
        return out

    def value(self, faces, f):
        """(R, C) float array: the vertex values ``f`` (N,) interpolated (0 on background)."""
        out = np.zeros(self.tri.shape)
        t = self.tri[self.fg]
        out[self.fg] = np.einsum("kc,kc->k", self.bary[self.fg], f[faces[t]])
        return out


def _render(rest, faces, height=520, width=1400):
    """Both views of the mesh at one scale: a list of :class:`_View`.

    The scale (pixels per unit) is the largest at which every view is at
    most ``height`` pixels high and all of them side by side at most
    ``width`` pixels wide.
    """
    normals = vertex_normals(rest, faces)
    vs = views(rest)
    ext = []
    for _, rot in vs:
        p = rest @ rot.T
        ext.append(p.max(axis=0)[:2] - p.min(axis=0)[:2])
    ext = np.maximum(np.array(ext), 1e-12 * max(float(np.max(ext)), 1e-300))
    scale = min((height - 8) / ext[:, 1].max(), (width - 8 * len(vs)) / ext[:, 0].sum())
    rows = int(np.ceil(ext[:, 1].max() * scale)) + 8
    return [_View(rest, faces, normals, v, scale, rows) for v in vs]


def _figure(vs, extra_width=0.0, title_lines=2):
    """A figure holding the rendered views side by side at their pixel size."""
    Figure, FigureCanvasAgg = _matplotlib()
    gap = 20
    width_px = sum(v.shape[1] for v in vs) + gap * (len(vs) + 1) + extra_width
    height_px = max(vs[0].shape[0], 200) + 22 * title_lines + 30
    fig = Figure(figsize=(max(width_px, 600) / _DPI, height_px / _DPI), dpi=_DPI,
                 facecolor=_BACKGROUND)
    FigureCanvasAgg(fig)
    W, Hf = max(width_px, 600), height_px
    x = gap + max(0, (W - width_px) / 2)
    axes = []
    for v in vs:
        rows, cols = v.shape
        ax = fig.add_axes([x / W, 10 / Hf, cols / W, rows / Hf])
        ax.set_axis_off()
        ax.text(0.5, 1.0, v.name, transform=ax.transAxes, ha="center", va="bottom",
                fontsize=9, color="0.35")
        axes.append(ax)
        x += cols + gap
    return fig, axes, x / W


def _save(fig, path):
    """Render ``fig`` to ``path`` as PNG, atomically."""
    path = Path(path)
    if not path.parent.is_dir():
        raise HsisError(f"{path}: the folder {path.parent} does not exist; create it first")
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=_DPI, facecolor=fig.get_facecolor())
    return path


def _label_spots(view, region, n):
    """Where to put each region's label in a view.

    Parameters
    ----------
    view : _View
    region : (R, C) int array
        Region of every supersample, -1 on background.
    n : int
        Number of regions.

    Returns
    -------
    dict
        ``{h: (column, row)}`` in output pixels, for every region with enough
        visible pixels: the visible pixel nearest the centroid of its
        visible pixels (so a label always sits on its own colour).
    """
    out = {}
    ss = view.ss
    r, c = np.nonzero(region >= 0)
    lab = region[r, c]
    minimum = 12 * ss * ss
    for h in range(n):
        m = lab == h
        if m.sum() < minimum:
            continue
        rr, cc = r[m], c[m]
        k = int(np.argmin((rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2))
        out[h] = ((cc[k] + 0.5) / ss, (rr[k] + 0.5) / ss)
    return out


def regions_picture(path, rest, faces, weights, title=None, _views=None):
    """Write ``regions.png``: each vertex in its dominant handle's colour.

    Parameters
    ----------
    path : str or os.PathLike
        PNG file to write.
    rest : (N, 3) float array
        Rest positions.
    faces : (F, 3) int array
        Triangles of the rest mesh.
    weights : (N, H) float array
        Skinning weights; vertex ``i`` is coloured by
        :math:`\\arg\\max_h w_{ih}`, every point of a triangle like its
        nearest corner. Each handle's number is drawn on its region where
        that region is visible.
    title : str, optional
        First line of the title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    rest, faces = _check_mesh(rest, faces)
    weights = np.asarray(weights, dtype=float)
    if weights.ndim != 2 or weights.shape[0] != rest.shape[0]:
        raise RigError(f"weights: expected an ({rest.shape[0]}, H) array (one row per rest "
                       f"vertex), got shape {weights.shape}; use the rig made for this mesh")
    H = weights.shape[1]
    dom = np.argmax(weights, axis=1)
    cols = palette(H)
    counts = np.bincount(dom, minlength=H)
    vs = _views or _render(rest, faces)
    fig, axes, _ = _figure(vs)
    for view, ax in zip(vs, axes):
        corner = view.corner(faces)
        region = np.where(corner >= 0, dom[np.maximum(corner, 0)], -1)
        rgb = cols[np.maximum(region, 0)]
        ax.imshow(view.image(rgb), interpolation="nearest")
        for h, (x, y) in _label_spots(view, region, H).items():
            ax.text(x, y, str(h), fontsize=7.5, ha="center", va="center", color="black",
                    bbox=dict(boxstyle="round,pad=0.18", fc="white", ec=cols[h], lw=1.2,
                              alpha=0.85))
    empty = int((counts == 0).sum())
    sub = (f"{H} handles: each vertex in the colour of its largest weight, "
           "handle numbers on their regions"
           + (f"; {empty} handle(s) are the largest weight of no vertex" if empty else ""))
    fig.suptitle((title + "\n" if title else "") + sub, fontsize=10, y=0.99, va="top")
    return _save(fig, path)


def error_picture(path, rest, faces, distances, title=None, _views=None):
    """Write ``error.png``: per-vertex reconstruction error on the rest mesh.

    Parameters
    ----------
    path : str or os.PathLike
        PNG file to write.
    rest : (N, 3) float array
        Rest positions.
    faces : (F, 3) int array
        Triangles of the rest mesh.
    distances : (P, N) or (N,) float array
        Vertex distances between each pose and its reconstruction, in the
        units of E_RMS (:func:`hsis_nlp.metrics.vertex_distances`); the
        picture shows the largest over poses, interpolated across each
        triangle.
    title : str, optional
        First line of the title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    rest, faces = _check_mesh(rest, faces)
    d = np.asarray(distances, dtype=float)
    if d.ndim == 2:
        d = d.max(axis=0)
    if d.shape != (rest.shape[0],) or not np.isfinite(d).all():
        raise HsisError(f"distances: expected ({rest.shape[0]},) or (P, {rest.shape[0]}) "
                        f"finite values, got shape {np.shape(distances)}")
    top = float(d.max()) if d.max() > 0 else 1.0
    norm = Normalize(0.0, top)
    cmap = colormaps["inferno"]
    vs = _views or _render(rest, faces)
    fig, axes, right = _figure(vs, extra_width=150)
    for view, ax in zip(vs, axes):
        val = view.value(faces, d)
        # the darkest end of the map is lifted a little so that shading still shows shape
        rgb = cmap(norm(val))[..., :3] * 0.88 + 0.12
        ax.imshow(view.image(rgb), interpolation="nearest")
    h_ax = axes[0].get_position()
    cax = fig.add_axes([right, h_ax.y0 + 0.1 * h_ax.height, 0.018, 0.8 * h_ax.height])
    cb = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), cax=cax)
    cb.set_label("largest distance over the poses\n(" + UNIT + ")", fontsize=7.5)
    cb.ax.tick_params(labelsize=7.5)
    sub = (f"reconstruction error of each vertex: largest {top:.4g}, "
           f"median {float(np.median(d)):.4g}")
    fig.suptitle((title + "\n" if title else "") + sub, fontsize=10, y=0.99, va="top")
    return _save(fig, path)


def per_pose_picture(path, per_pose, e_rms=None, names=None, title=None):
    """Write ``per_pose.png``: E_RMS of every pose as a bar.

    Parameters
    ----------
    path : str or os.PathLike
        PNG file to write.
    per_pose : (P,) float array
        E_RMS of each pose (``evaluate(...)["per_pose"]``).
    e_rms : float, optional
        Overall E_RMS, drawn as a line; default
        :math:`\\sqrt{\\frac1P \\sum_p e_p^2}`.
    names : sequence of P str, optional
        Pose labels (file names); default ``0 .. P-1``.
    title : str, optional
        First line of the title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    Figure, FigureCanvasAgg = _matplotlib()
    e = np.asarray(per_pose, dtype=float).ravel()
    if e.size == 0 or not np.isfinite(e).all():
        raise HsisError(f"per_pose: expected P >= 1 finite values, got {e.size}")
    P = e.size
    if names is None:
        names = [str(p) for p in range(P)]
    names = [str(n) for n in names]
    if len(names) != P:
        raise HsisError(f"names: {len(names)} pose names for {P} poses")
    total = float(np.sqrt(np.mean(e ** 2))) if e_rms is None else float(e_rms)
    fig = Figure(figsize=(min(max(6.0, 0.28 * P + 2.0), 20.0), 4.2), dpi=_DPI,
                 facecolor=_BACKGROUND)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(P)
    ax.bar(x, e, color="#4c72b0", width=0.8)
    ax.axhline(total, color="#c44e52", lw=1.2, label=f"E_RMS of all poses {total:.4g}")
    worst = int(np.argmax(e))
    ax.bar([worst], [e[worst]], color="#dd8452", width=0.8,
           label=f"worst pose: {names[worst]} ({e[worst]:.4g})")
    step = max(1, int(np.ceil(P / 40)))
    ax.set_xticks(x[::step])
    short = [n[:-4] if n.lower().endswith((".obj", ".ply", ".off")) else n for n in names]
    ax.set_xticklabels(short[::step], rotation=90 if P > 12 else 0, fontsize=7 if P > 12 else 9)
    ax.set_xlim(-0.6, P - 0.4)
    ax.set_xlabel("pose")
    ax.set_ylabel("E_RMS")
    ax.set_ylim(0, max(float(e.max()), total) * 1.15)
    ax.legend(loc="upper right", fontsize=8, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    sub = f"E_RMS per pose ({UNIT})"
    fig.suptitle((title + "\n" if title else "") + sub, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def write_pictures(out, rest, faces, rig, poses=None, names=None, title=None):
    """Write the pictures of a rig into a folder.

    Parameters
    ----------
    out : str, os.PathLike or callable
        Folder (created if missing), or ``out(name) -> path`` giving the file
        to write for each name of :data:`NAMES` (e.g. the ``path`` of an
        :meth:`hsis_nlp.output.OutputDir.batch`).
    rest : (N, 3) float array
        Rest positions.
    faces : (F, 3) int array
        Triangles of the rest mesh.
    rig : Rig
        ``weights`` (N, H) and ``transforms`` (P, H, 3, 4).
    poses : (P, N, 3) float array, optional
        The animation the rig was made from; without it only
        ``regions.png`` is written.
    names : sequence of P str, optional
        Pose labels of ``per_pose.png``.
    title : str, optional
        First line of every picture's title.

    Returns
    -------
    list of pathlib.Path
        The files written: ``regions.png``, then with poses ``error.png``
        and ``per_pose.png``.
    """
    rest, faces = _check_mesh(rest, faces)
    ev = None
    if poses is not None:
        ev = evaluate(rest, poses, rig)  # checks N and P, before anything is drawn
    elif rig.n_vertices != rest.shape[0]:
        raise RigError(f"the rig has {rig.n_vertices} vertices but the mesh has "
                       f"{rest.shape[0]}; use the rig made for this mesh")
    if callable(out):
        target = out
    else:
        Path(out).mkdir(parents=True, exist_ok=True)
        target = Path(out).joinpath
    vs = _render(rest, faces)  # once for both mesh pictures
    written = [regions_picture(target(NAMES[0]), rest, faces, rig.weights, title, vs)]
    if ev is not None:
        d = vertex_distances(rest, poses, rig.reconstruct(rest))
        t = ((title + "; " if title else "")
             + f"E_RMS {ev['e_rms']:.4g}, max distance {ev['max_distance']:.4g}")
        written.append(error_picture(target(NAMES[1]), rest, faces, d, t, vs))
        written.append(per_pose_picture(target(NAMES[2]), ev["per_pose"], ev["e_rms"],
                                        names, title))
    return written
