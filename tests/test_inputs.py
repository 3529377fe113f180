"""Bad input fails clearly, before anything is compiled: every case names the field,
the value and what is allowed (issue 4, item 3)."""

import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import scenarios

BASE = """
[case]
dim = 2
[box]
size = [1e-3, 1e-3]
[particles]
n = 4
diameter = 2e-5
"""


def case_text(**sections):
    """BASE with extra sections/fields (later keys win in our merge)."""
    import tomllib

    raw = tomllib.loads(BASE)
    for sec, fields in sections.items():
        raw.setdefault(sec, {}).update(fields)
    return raw


def err(raw) -> str:
    with pytest.raises(jc.ConfigError) as info:
        case = scenarios.load_case(raw)
        scenarios.build(case)
    return str(info.value)


def test_valid_base_case_builds():
    config, params, state = scenarios.build(scenarios.load_case(case_text()))
    assert config.capacity == 4 and int(state.n_alive) == 4
    assert np.allclose(np.asarray(state.radius)[:4], 1e-5)


@pytest.mark.parametrize("section, field, value, words", [
    ("particles", "diameter", -1e-6, ["diameter", "-1e-06", "(0, inf)"]),
    ("particles", "diameter", 0.0, ["diameter", "0.0", "(0, inf)"]),
    ("params", "particle_density", -5.0, ["particle_density", "-5.0", "(0, inf)"]),
    ("time", "dt", 0.0, ["dt", "0.0", "(0, inf)"]),
    ("time", "dt", -1e-3, ["dt", "-0.001"]),
    ("params", "fluid_viscosity", -1e-5, ["fluid_viscosity", "-1e-05", "[0, inf)"]),
    ("params", "restitution", 1.5, ["restitution", "1.5", "[0, 1]"]),
    ("params", "restitution", -0.1, ["restitution", "-0.1", "[0, 1]"]),
    ("params", "friction", -0.2, ["friction", "-0.2", "[0, inf)"]),
    ("params", "hamaker", -1e-19, ["hamaker", "-1e-19", "[0, inf)"]),
    ("params", "contact_distance", 0.0, ["contact_distance", "0.0", "(0, inf)"]),
    ("params", "contact_distance", -4e-10, ["contact_distance", "-4e-10"]),
    ("params", "poisson_ratio", 0.5, ["poisson_ratio", "0.5", "(-1, 0.5)"]),
    ("particles", "n", 0, ["n", "0", "[1, inf)"]),
    ("model", "drag", "stoke", ["drag", "'stoke'", "'stokes'"]),
    ("model", "merge", "yes", ["merge", "'yes'", "true or false"]),
    ("particles", "n", 2.5, ["n", "2.5", "integer"]),
    ("particles", "n", True, ["n", "True"]),
])
def test_bad_value_names_field_value_and_range(section, field, value, words):
    msg = err(case_text(**{section: {field: value}}))
    assert f"[{section}]" in msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("size", [[0.0, 1e-3], [-1e-3, 1e-3]])
def test_non_positive_box(size):
    msg = err(case_text(box={"size": size}))
    assert "size[0]" in msg and "(0, inf)" in msg


def test_box_with_wrong_number_of_extents():
    msg = err(case_text(box={"size": [1e-3, 1e-3, 1e-3]}))
    assert "size" in msg and "3 components" in msg and "dim = 2" in msg


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_nan_and_inf_in_case(value):
    msg = err(case_text(params={"hamaker": value}))
    assert "hamaker" in msg and "finite" in msg


def test_nan_in_vector_field():
    msg = err(case_text(params={"gravity": [0.0, float("nan")]}))
    assert "gravity[1]" in msg and "finite" in msg


def test_unknown_field_names_it_and_the_allowed_fields():
    msg = err(case_text(params={"restitutoin": 0.9}))
    assert "'restitutoin'" in msg and "[params]" in msg
    assert "restitution" in msg and "hamaker" in msg  # the allowed fields


def test_unknown_section_names_it():
    msg = err(case_text(partciles={"n": 3}))
    assert "[partciles]" in msg and "particles" in msg


def test_invalid_toml_is_a_config_error():
    with pytest.raises(jc.ConfigError, match="invalid TOML"):
        scenarios.parse_case("[box\nsize = 1", source="x.toml")


def test_missing_case_file():
    with pytest.raises(jc.ConfigError, match="does not exist"):
        scenarios.load_case("/nonexistent/case.toml")


def test_box_smaller_than_a_particle():
    msg = err(case_text(particles={"placement": "given", "positions": [[5e-4, 5e-4]],
                                   "radii": [1e-3]}))
    assert "does not fit in the box" in msg and "particle 0" in msg


def test_too_many_particles_for_the_box():
    msg = err(case_text(particles={"n": 10_000, "diameter": 1e-4}))
    assert "10000 particles" in msg and "do not fit" in msg


def test_overlapping_given_particles():
    msg = err(case_text(particles={"placement": "given",
                                   "positions": [[4e-4, 5e-4], [4.1e-4, 5e-4]],
                                   "radii": [1e-5]}))
    assert "overlap" in msg and "particles 0 and 1" in msg


def test_particle_outside_the_box():
    msg = err(case_text(particles={"placement": "given",
                                   "positions": [[2e-3, 5e-4]], "radii": [1e-5]}))
    assert "outside the box" in msg and "particle 0" in msg


def test_given_position_with_wrong_dimension():
    msg = err(case_text(particles={"placement": "given",
                                   "positions": [[1e-4, 2e-4, 3e-4]], "radii": [1e-5]}))
    assert "positions[0]" in msg and "3 components" in msg


def test_more_particles_than_capacity():
    msg = err(case_text(model={"capacity": 2}))
    assert "capacity = 2" in msg and "4 particles" in msg


def test_chunk_not_multiple_of_record_every():
    msg = err(case_text(time={"chunk_steps": 100, "record_every": 7}))
    assert "chunk_steps = 100" in msg and "record_every = 7" in msg


# Direct API (no case file): init_state and the placement helpers.
def test_init_state_rejects_wrong_shapes_nan_and_capacity():
    config = jc.Config(dim=2, box=(1.0, 1.0), dt=1e-3, capacity=2)
    params = jc.Params.tio2(2)
    with pytest.raises(jc.ConfigError, match="shape"):
        jc.init_state(config, params, np.zeros((2, 3)) + 0.5, 0.01)
    with pytest.raises(jc.ConfigError, match="not finite"):
        jc.init_state(config, params, [[0.5, np.nan]], 0.01)
    with pytest.raises(jc.ConfigError, match="capacity"):
        jc.init_state(config, params, [[0.2, 0.2], [0.5, 0.5], [0.8, 0.8]], 0.01)
    with pytest.raises(jc.ConfigError, match="radius of particle 0"):
        jc.init_state(config, params, [[0.5, 0.5]], -0.01)


def test_bad_file_input(tmp_path):
    p = tmp_path / "parts.csv"
    p.write_text("x,y,r\n0.1,0.2,0.01\n")
    msg = err(case_text(particles={"placement": "file", "file": str(p)}))
    assert "missing columns ['radius']" in msg
    msg = err(case_text(particles={"placement": "file", "file": str(tmp_path / "no")}))
    assert "does not exist" in msg


def test_every_builtin_case_is_valid():
    names = scenarios.builtin_names()
    assert {"demo", "hypothesis1", "hypothesis2", "hypothesis3"} <= set(names)
    for case in scenarios.builtin_cases():
        assert case.data["case"]["mechanism"], case.name  # says what drives collisions
        config, params, state = scenarios.build(case)
        assert int(state.n_alive) == len(np.asarray(state.alive).nonzero()[0]) > 0


def test_reference_lists_every_field_with_unit():
    ref = scenarios.reference_markdown()
    for section, fields in scenarios.SCHEMA.items():
        assert f"**[{section}]**" in ref
        for key, f in fields.items():
            assert f"| `{key}` |" in ref
            assert f.unit


def test_readme_reference_and_top_level_cases_are_in_sync():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert scenarios.reference_markdown() in (root / "README.md").read_text()
    for name in scenarios.builtin_names():
        shipped = (root / "jaxcoh" / "cases" / f"{name}.toml").read_text()
        assert (root / "cases" / f"{name}.toml").read_text() == shipped, name


def _gas(n, dim, box, seed=0):
    from jaxcoh import initial

    rng = np.random.default_rng(seed)
    cfg = jc.Config(dim=dim, box=(box,) * dim, dt=1e-6, capacity=n)
    p = jc.Params.tio2(dim)
    r = np.full(n, 0.5e-6)
    pos = initial.place(r, cfg.box, rng, method="random")
    return cfg, jc.init_state(cfg, p, pos, r, velocity=rng.normal(0, 0.05, (n, dim)))


def test_a_list_too_large_for_int32_indices_is_a_config_error(monkeypatch):
    """jax-md's rebuild tries each body against every slot of the 3^dim cells around
    it (cell capacity: the fullest cell times the capacity multiplier, plus the extra
    per-body slot) and numbers those candidates with an int32 cumulative sum: past
    2^31 - 1 (a 1e6-body 3-D box of the reference case: 7.3e9) jax-md fails with an
    OverflowError 20 s into the allocation. jaxcoh's count of them equals what jax-md
    allocates, and a jax-md build whose count is over the limit is refused up front,
    with the sizes (``jax_md_build``: ensembles build their lists so)."""
    from jaxcoh import neighbors

    cfg, st = _gas(400, 3, 4e-5)
    lst = jc.allocate(cfg, st, jax_md_build=True)
    assert lst.nl.cell_list_fn is not None  # a cell list, 3^3 cells a body
    entries, per_body = neighbors.rebuild_candidates(
        cfg, st, lst.cutoff + lst.skin, cfg.neighbor_capacity_multiplier, 1, True)
    assert per_body == 27 * lst.nl.cell_list_capacity and entries == 400 * per_body
    monkeypatch.setattr(neighbors, "INDEX_MAX", entries)
    jc.allocate(cfg, st, jax_md_build=True)  # at the limit: built
    monkeypatch.setattr(neighbors, "INDEX_MAX", entries - 1)
    with pytest.raises(jc.ConfigError) as info:
        jc.allocate(cfg, st, jax_md_build=True)
    text = str(info.value)
    assert f"400 x {per_body} = {entries:.3g} candidate pairs" in text, text
    assert f"27 cells of up to {lst.nl.cell_list_capacity} bodies" in text, text
    assert f"{entries - 1}" in text and "smaller dt" in text, text


def test_a_list_with_cells_is_built_on_sorted_cells_past_jax_mds_limit(monkeypatch):
    """``allocate`` builds a list with cells by ``sorted_cells_allocate`` (a counting
    pass, then the rebuild on sorted cells), which never numbers all of jax-md's
    candidates: with the int32 limit below jax-md's count the list is still built,
    holds every pair within its radius once (brute force), with jax-md's buffer
    (rounded up to whole blocks of broad.BLOCK entries) and cell capacity. (Runs on
    such lists equal runs on jax-md's: test_ensemble's
    test_members_with_cell_lists_equal_their_single_runs steps single runs, whose
    lists are built on sorted cells, against ensemble members, built by jax-md.) A
    list whose buffer itself passes the limit is refused, naming its pairs and
    buffer."""
    from jaxcoh import broad, neighbors

    cfg, st = _gas(400, 3, 4e-5)
    ref = jc.allocate(cfg, st, jax_md_build=True)
    entries, _ = neighbors.rebuild_candidates(
        cfg, st, ref.cutoff + ref.skin, cfg.neighbor_capacity_multiplier, 1, True)
    monkeypatch.setattr(neighbors, "INDEX_MAX", entries - 1)
    lst = jc.allocate(cfg, st)
    want = neighbors.brute_force_pairs(st.position, lst.radius)
    assert len(want) > 100
    assert neighbors.listed_pairs(lst) == want == neighbors.listed_pairs(ref)
    held = np.asarray(lst.idx)
    assert int(np.sum(held[0] < 400)) == len(want)  # each pair once
    block = broad.BLOCK
    assert lst.nl.max_occupancy == -(-ref.nl.max_occupancy // block) * block
    assert lst.nl.cell_list_capacity == ref.nl.cell_list_capacity
    assert int(lst.nl.error.code) == 0 and hasattr(lst.rebuild, "sorted_cells")
    monkeypatch.setattr(neighbors, "INDEX_MAX", lst.nl.max_occupancy - 1)
    with pytest.raises(jc.ConfigError) as info:
        jc.allocate(cfg, st)
    text = str(info.value)
    assert f"it holds {len(want):.3g} pairs" in text, text
    assert f"a buffer of {lst.nl.max_occupancy:.3g} slots" in text, text


def test_an_ensemble_member_whose_list_is_too_large_is_named(monkeypatch):
    """ensemble.allocate checks every member's list, not only the first's: with the
    limit between the two members' candidate counts (the second member's bodies
    crowd into an eighth of the box), the ensemble is refused, naming member 1,
    before any list is built; at the second's count it is built."""
    from jaxcoh import ensemble, initial, neighbors

    cfg, spread = _gas(400, 3, 4e-5)
    rng = np.random.default_rng(1)
    r = np.full(400, 0.5e-6)
    pos = initial.place(r, cfg.box, rng, method="random",
                        region=((0.0,) * 3, (2e-5,) * 3))
    crowded = jc.init_state(cfg, jc.Params.tio2(3), pos, r,
                            velocity=rng.normal(0, 0.05, (400, 3)))
    members = [spread, crowded]
    cutoff = max(neighbors.required_cutoff(cfg, s) for s in members)
    radius = cutoff + neighbors.default_skin(cfg, cutoff)
    counts = [neighbors.rebuild_candidates(cfg, s, radius,
                                           cfg.neighbor_capacity_multiplier, 1,
                                           True)[0] for s in members]
    assert counts[0] < counts[1], counts
    batch = ensemble.stack(members)
    built = []
    monkeypatch.setattr(neighbors, "_neighbor_fn",
                        lambda *a, f=neighbors._neighbor_fn: built.append(a) or f(*a))
    monkeypatch.setattr(neighbors, "INDEX_MAX", counts[1] - 1)
    with pytest.raises(jc.ConfigError) as info:
        ensemble.allocate(cfg, batch)
    text = str(info.value)
    assert text.startswith("ensemble member 1: "), text
    assert f"400 x {counts[1] // 400} = {counts[1]:.3g} candidate pairs" in text, text
    assert built == []  # refused before any list was built
    monkeypatch.setattr(neighbors, "INDEX_MAX", counts[1])
    lists = ensemble.allocate(cfg, batch)
    assert np.shape(lists.idx)[0] == 2 and built


def test_a_list_without_cells_counts_every_slot(monkeypatch):
    """Without a cell list (at most 256 slots here; also fewer than 3 cells a side,
    or more than ~8 cells a slot) each body is tried against every slot: N^2
    candidates."""
    from jaxcoh import neighbors

    cfg, st = _gas(100, 2, 2e-5)
    lst = jc.allocate(cfg, st)
    assert lst.nl.cell_list_fn is None and not lst.all_pairs
    monkeypatch.setattr(neighbors, "INDEX_MAX", 100 * 100 - 1)
    with pytest.raises(jc.ConfigError, match=r"every slot .* 100 x 100 = 1e\+04"):
        jc.allocate(cfg, st)
