"""The evaluation protocol's splits (sim/routes.py SPLITS): train, validation and evaluation share
no route (by name or by shape) and so no (route, seed) episode, whatever the seed bases; the
evaluation split holds what the tables always used; the shipped files are the generator's."""

from __future__ import annotations

import numpy as np
import pytest

from sim.eval_suite import plan, split_plan
from sim.routes import (
    GENERATOR_SEEDS,
    SEED_STRIDE,
    SHAPES,
    SPLITS,
    generate,
    load_routes,
    save_routes,
    split_of,
)


def test_the_splits_share_no_route_by_name_or_by_shape():
    sets = {name: load_routes(sp.routes) for name, sp in SPLITS.items()}
    names = [r.name for routes in sets.values() for r in routes]
    assert len(names) == len(set(names))
    shapes = [np.round(r.waypoints, 3) for routes in sets.values() for r in routes]
    for i, a in enumerate(shapes):
        for b in shapes[i + 1:]:
            assert a.shape != b.shape or not np.allclose(a, b, atol=0.05)
    assert len({sp.routes for sp in SPLITS.values()}) == len(SPLITS)


def test_no_route_seed_pair_is_in_two_splits_whatever_the_seed_bases():
    rng = np.random.default_rng(0)
    for trial in range(20):
        bases = {name: None if trial == 0 else sorted(set(rng.integers(0, 9, 3).tolist()))
                 for name in SPLITS}
        plans = {name: set(split_plan(name, 40, bases[name])) for name in SPLITS}
        names = list(plans)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                assert not plans[a] & plans[b], (a, b, bases)


def test_the_default_seed_bases_are_disjoint_too():
    seeds = {name: {s for _, s in split_plan(name, SEED_STRIDE)} for name in SPLITS}
    names = list(seeds)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not seeds[a] & seeds[b], (a, b)


def test_the_evaluation_split_holds_what_the_tables_always_used():
    ev = split_of("evaluation")
    assert ev.routes == "eval" and ev.seeds == (0, 1)
    pairs = split_plan("evaluation", 10)
    assert {s for _, s in pairs} == set(range(10)) | set(range(1000, 1010))
    assert pairs == plan("eval", 10, [0, 1])
    assert [r for r, _ in pairs[:6]] == [r.name for r in load_routes("eval")]


def test_the_shipped_route_files_are_what_the_generator_makes(tmp_path):
    from sim.routes import DATA

    for which, shapes in SHAPES.items():
        out = tmp_path / f"{which}.json"
        save_routes(generate(shapes, GENERATOR_SEEDS[which]), out)
        assert out.read_bytes() == (DATA / f"routes_{which}.json").read_bytes(), which


def test_a_plan_that_would_overlap_seed_bases_or_an_unknown_split_is_refused():
    with pytest.raises(ValueError, match="at most 1000 episodes per seed base"):
        plan("validation", SEED_STRIDE + 1, [2, 3])
    with pytest.raises(ValueError, match="repeat"):
        plan("validation", 3, [2, 2])
    with pytest.raises(ValueError, match="unknown split 'test'; choose from train, validation"):
        split_of("test")
