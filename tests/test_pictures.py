"""Pictures of a rig (regions, error, per pose) and `hsis show`."""

import matplotlib.image as mpimg
import numpy as np
import pytest

from hsis_nlp import HsisError, Rig
from hsis_nlp.cli import main
from hsis_nlp.pictures import palette, per_pose_picture, regions_picture, write_pictures
from hsis_nlp.rig import save_rig
from hsis_nlp.synthetic import make_animation, write_animation


@pytest.fixture(scope="module")
def anim():
    # the creature: every handle has its own limb or body part to colour
    return make_animation(n_handles=7, n_poses=4, shape="creature", resolution=14, seed=1)


def _noisy(rig, scale=0.02, seed=0):
    """The ground-truth rig with its transforms perturbed (a rig with some error)."""
    rng = np.random.default_rng(seed)
    return Rig(rig.weights, rig.transforms + scale * rng.standard_normal(rig.transforms.shape))


def _rgb(path):
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    return img[..., :3].astype(float)


def _not_blank(img):
    """At least 5% of the pixels are not background white, in more than one colour."""
    ink = (img < 0.97).any(axis=2)
    assert ink.mean() > 0.05
    assert img[ink].std(axis=0).max() > 0.05


def _colours_present(img, colours, min_pixels=30, tol=0.012):
    """Which of ``colours`` appear, shaded (scaled) or not, on at least min_pixels pixels.

    Shading multiplies a colour, so the chromaticity rgb / (r + g + b) is what a
    region keeps at every brightness.
    """
    px = img.reshape(-1, 3)
    s = px.sum(axis=1)
    px = px[(s > 0.3) & (px.max(axis=1) - px.min(axis=1) > 0.03)]  # coloured, not grey/black
    chrom = px / px.sum(axis=1, keepdims=True)
    ref = colours / colours.sum(axis=1, keepdims=True)
    d = np.linalg.norm(chrom[:, None, :] - ref[None], axis=2)
    nearest = np.argmin(d, axis=1)
    close = d[np.arange(len(d)), nearest] < tol
    counts = np.bincount(nearest[close], minlength=len(colours))
    return counts >= min_pixels


def test_palette_colours_are_distinct_after_shading():
    cols = palette(40)
    chrom = cols / cols.sum(axis=1, keepdims=True)
    d = np.linalg.norm(chrom[:, None] - chrom[None], axis=2)
    assert d[~np.eye(40, dtype=bool)].min() > 0.03


def test_regions_show_every_handle_in_its_colour(anim, tmp_path):
    H = anim.rig.n_handles
    path = regions_picture(tmp_path / "regions.png", anim.rest, anim.faces, anim.rig.weights)
    img = _rgb(path)
    _not_blank(img)
    # the regions' palette shows at least H distinct colours, one per handle ...
    present = _colours_present(img, palette(H))
    assert present.sum() >= H
    # ... and a rig whose weights all pick handle 0 shows only that one
    w = np.zeros_like(anim.rig.weights)
    w[:, 0] = 1.0
    one = _rgb(regions_picture(tmp_path / "one.png", anim.rest, anim.faces, w))
    assert _colours_present(one, palette(H)).sum() == 1


def test_write_pictures_with_poses(anim, tmp_path):
    rig = _noisy(anim.rig)
    names = [f"pose{p}.obj" for p in range(anim.poses.shape[0])]
    files = write_pictures(tmp_path / "pics", anim.rest, anim.faces, rig, anim.poses, names)
    assert [f.name for f in files] == ["regions.png", "error.png", "per_pose.png"]
    for f in files:
        _not_blank(_rgb(f))
    # the error map uses the colour map over much of the mesh (not one flat colour)
    err = _rgb(files[1])
    ink = (err < 0.97).any(axis=2)
    assert len(np.unique((err[ink] * 32).astype(int), axis=0)) > 50
    assert not list((tmp_path / "pics").glob(".*"))  # no temporary files left


def test_regions_only_without_poses(anim, tmp_path):
    files = write_pictures(tmp_path / "p", anim.rest, anim.faces, anim.rig)
    assert [f.name for f in files] == ["regions.png"]


def test_bad_inputs_are_refused_before_drawing(anim, tmp_path):
    with pytest.raises(HsisError, match="vertices"):
        write_pictures(tmp_path / "x", anim.rest[:-1], anim.faces[:1], anim.rig)
    with pytest.raises(HsisError, match="poses"):
        write_pictures(tmp_path / "x", anim.rest, anim.faces, anim.rig, anim.poses[:2])
    with pytest.raises(HsisError, match="names"):
        per_pose_picture(tmp_path / "pp.png", [1.0, 2.0], names=["a"])
    assert not (tmp_path / "x").exists()


def test_cli_show(anim, tmp_path, capsys):
    paths = write_animation(tmp_path / "anim", anim)
    rig_file = save_rig(tmp_path / "noisy.npz", _noisy(anim.rig))
    out = tmp_path / "show"
    code = main(["show", str(paths.rest), str(rig_file), str(tmp_path / "anim" / "poses"),
                 "-o", str(out)])
    assert code == 0
    assert sorted(p.name for p in out.iterdir() if p.name != ".hsis-written.json") == ["error.png", "per_pose.png", "regions.png"]
    assert "regions.png, error.png, per_pose.png" in capsys.readouterr().out
    # SSD skin text works as well, and without poses only the regions are drawn
    txt = tmp_path / "rig.txt"
    _noisy(anim.rig).save(txt)
    assert main(["show", str(paths.rest), str(txt), "-o", str(tmp_path / "t")]) == 0
    assert [p.name for p in (tmp_path / "t").iterdir() if p.name != ".hsis-written.json"] == ["regions.png"]
    # a rig of another mesh: an error, nothing written
    small = make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8)
    other = save_rig(tmp_path / "other.npz", small.rig)
    assert main(["show", str(paths.rest), str(other), "-o", str(tmp_path / "bad")]) == 2
    assert "vertices" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
