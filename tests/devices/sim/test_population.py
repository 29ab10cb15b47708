"""The shipped population loads, its families are disjoint and balanced, its truth follows the rule."""

import json

import numpy as np
import pytest

from echogui import paths
from echogui.core.phantoms import list_phantoms, load_phantom
from echogui.devices.sim import population as pop
from echogui.devices.sim.patient import pmi_by_rule
from echogui.devices.sim.trials import TRIAL_SEEDS


def test_a_population_body_loads_with_the_shipped_triangulation():
    b = pop.load_body("tune-03")
    ref = load_phantom("male_stocky")
    assert b.source == "population" and b.family == "tune" and b.vertices.shape == ref.vertices.shape
    np.testing.assert_array_equal(b.faces, ref.faces)
    assert {"joint-l-clavicle", "joint-l-shoulder", "joint-head", "joint-neck"} <= set(b.joints)
    # the PMI shipped in the JSON is the rule's on the stored vertices
    pmi, normal, c = pmi_by_rule(b.vertices, b.faces, b.joints, pop.load_rig().arms)
    np.testing.assert_allclose(pmi, b.pmi_m, atol=2e-5)
    assert 0.08 <= c["lateral_offset_m"] <= 0.115 and normal[2] > 0.5


def test_a_shipped_phantom_loads_as_a_body_with_its_head_joint():
    b = pop.load_body("female_muscular")
    assert b.source == "shipped" and b.meta["name"] == "female_muscular"
    head, neck = b.joints["joint-head"], b.joints["joint-neck"]
    assert 0.05 < head[1] - neck[1] < 0.15   # the head joint sits headward of the neck joint


def test_unknown_bodies_are_input_errors():
    from echogui.core.errors import InputError

    for name in ("tune-42", "nobody", "holdout-01"):
        with pytest.raises(InputError):
            pop.load_body(name)


def test_families_are_disjoint_and_balanced():
    ids = {f: pop.family_bodies(f) for f in pop.FAMILIES}
    all_ids = [i for f in ids.values() for i in f]
    assert len(all_ids) == len(set(all_ids)) == 10 * len(pop.FAMILIES)
    assert not set(all_ids) & set(list_phantoms())   # never an atlas: not in resources/phantoms
    metas = {f: json.loads((paths.POPULATION_DIR / f"{f}.json").read_text()) for f in pop.FAMILIES}
    assert len({m["seed"] for m in metas.values()}) == len(pop.FAMILIES)
    assert len({TRIAL_SEEDS[f] for f in pop.FAMILIES} | {TRIAL_SEEDS["seed"]}) == len(pop.FAMILIES) + 1
    for f, m in metas.items():
        sexes = [b["sex"] for b in m["bodies"]]
        assert sexes.count("female") == 4 and sexes.count("male") == 4 and sexes.count("intermediate") == 2
        weights = sorted(b["macro"]["weight"] for b in m["bodies"])
        assert weights[0] < 0.2 and weights[-1] > 0.8          # a spread of builds
        # no two bodies alike, within or across families
    verts = np.stack([pop.load_body(i).vertices for i in all_ids])
    d = np.abs(verts[:, None, ::50] - verts[None, :, ::50]).max(axis=(2, 3))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.005


def test_the_population_fits_its_size_budget():
    size = sum(p.stat().st_size for p in paths.POPULATION_DIR.iterdir())
    assert size < 4e6
