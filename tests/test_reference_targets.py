"""Error targets on the shared animations (issue 3), read from ../shared/data."""

import pytest

from hsis_nlp import load_animation, skin
from hsis_nlp.data import dataset_paths


@pytest.mark.slow
def test_cat_poses_10_handles_beats_published_hsis(shared_data):
    rest_path, poses_glob = dataset_paths("cat-poses")
    rest, faces, poses = load_animation(rest_path, poses_glob)
    rig, report = skin(rest, faces, poses, handles=10)
    # published HSIS: 6.575; target <= 3.8
    assert report["e_rms"] <= 3.8
    # the plain HSIS pipeline (before refinement) equals the flat error when the
    # simplex encloses every point: target <= 4.25
    assert report["flat_lower_bound_e_rms"] <= 4.25
    assert report["e_rms"] <= report["flat_lower_bound_e_rms"] + 1e-6


@pytest.mark.parametrize("name", ["cube", "cylinder"])
def test_ground_truth_rigs_are_recovered(shared_data, name):
    rest_path, poses_glob = dataset_paths(name)
    rest, faces, poses = load_animation(rest_path, poses_glob)
    rig, report = skin(rest, faces, poses, handles=4)
    # synthetic 4-bone LBS rigs: target E_RMS <= 0.1
    assert report["e_rms"] <= 0.1
    assert rig.weights.min() >= 0
