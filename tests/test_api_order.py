"""One argument order in the Python API: skin(anim) / skin(rest, faces, poses), evaluate(anim, rig)."""

import warnings

import numpy as np
import pytest

from hsis_nlp import HsisError, evaluate, load_animation, skin
from hsis_nlp.synthetic import make_animation, write_animation

KW = dict(handles=3, refine=False, flat_options={"max_iter": 200})


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=4)


def test_skin_takes_the_animation_whole_or_its_arrays_in_load_order(anim, tmp_path):
    paths = write_animation(tmp_path / "a", anim)
    loaded = load_animation(paths.rest, paths.poses)
    rest, faces, poses = loaded  # the order load_animation gives
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither form warns
        rig_a, rep_a = skin(loaded, **KW)
        rig_b, rep_b = skin(rest, faces, poses, **KW)
        rig_c, _ = skin(rest, faces=faces, poses=poses, **KW)
    assert rep_a["e_rms"] == pytest.approx(rep_b["e_rms"], rel=1e-9)
    np.testing.assert_allclose(rig_a.weights, rig_b.weights)
    np.testing.assert_allclose(rig_a.weights, rig_c.weights)
    # the old order (rest, poses, faces) still works, and says it is old
    with pytest.warns(DeprecationWarning, match="old argument order"):
        rig_d, rep_d = skin(rest, poses, faces, **KW)
    assert rep_d["e_rms"] == pytest.approx(rep_a["e_rms"], rel=1e-9)
    # evaluate takes the animation whole too
    assert evaluate(loaded, rig_a) == evaluate(rest, poses, rig_a)
    assert evaluate(loaded, rig_a)["e_rms"] == pytest.approx(rep_a["e_rms"], rel=1e-9)


def test_skin_argument_errors(anim):
    with pytest.raises(HsisError, match="faces and poses missing"):
        skin(anim.rest, **KW)
    with pytest.raises(HsisError, match="given whole"):
        skin(anim, anim.faces, **KW)
    with pytest.raises(HsisError, match="evaluate"):
        evaluate(anim, "rig.npz")
