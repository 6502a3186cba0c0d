"""Error targets on the shared animations, read from ../shared/data.

Every case of ``reference/references.json`` with a published value is a
test: ``skin`` with its default options must reach E_RMS <= 0.6 x the
published HSIS value, or 0.6 x Le & Deng's SSD affine value where no HSIS
value is published (lion-poses). horse-gallop H=30, once left out for CI's
time (200 s, most of it a simplex stage that ran to its time limit), is in
since its simplex stage reaches its minimum in about 20 s (results/benchmark.md).
"""

import json

import pytest

from hsis_nlp import load_animation, skin
from hsis_nlp.data import dataset_paths

#: (dataset, H) of every published case
CASES = [("cat-poses", 10), ("cat-poses", 15), ("cat-poses", 20), ("cat-poses", 25),
         ("horse-gallop", 10), ("horse-gallop", 20), ("horse-gallop", 30),
         ("lion-poses", 10), ("lion-poses", 21)]
#: the fraction of the published value each case must reach
FRACTION = 0.6


def _published(data, dataset, handles):
    refs = json.loads((data / "reference" / "references.json").read_text())
    for case in refs["cases"]:
        if case["dataset"] == dataset and case["handles"] == handles:
            if case.get("hsis") is not None:
                return "hsis", case["hsis"]
            return "ssd_affine", case["ssd_affine"]
    raise AssertionError(f"references.json has no case {dataset} H={handles}")


def test_every_published_case_is_covered(shared_data):
    refs = json.loads((shared_data / "reference" / "references.json").read_text())
    published = {(c["dataset"], c["handles"]) for c in refs["cases"]}
    assert published == set(CASES)


@pytest.mark.slow
@pytest.mark.parametrize("dataset,handles", CASES)
def test_skin_beats_the_published_error(shared_data, dataset, handles):
    source, value = _published(shared_data, dataset, handles)
    rest_path, poses_glob = dataset_paths(dataset)
    rest, faces, poses = load_animation(rest_path, poses_glob)
    rig, report = skin(rest, faces, poses, handles=handles)
    assert report["e_rms"] <= FRACTION * value, (source, value, report["e_rms"])
    # the plain HSIS rig reaches the flat when the simplex encloses every point, and
    # refinement never goes above it
    assert report["e_rms"] <= report["flat_lower_bound_e_rms"] + 1e-6


@pytest.mark.parametrize("name", ["cube", "cylinder"])
def test_ground_truth_rigs_are_recovered(shared_data, name):
    rest_path, poses_glob = dataset_paths(name)
    rest, faces, poses = load_animation(rest_path, poses_glob)
    rig, report = skin(rest, faces, poses, handles=4)
    # synthetic 4-bone LBS rigs: target E_RMS <= 0.1
    assert report["e_rms"] <= 0.1
    assert rig.weights.min() >= 0
