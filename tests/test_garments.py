"""Garment meshes: valid triangles, real sizes, two stitched layers with real openings,
determinism, bending pairs, OBJ files."""
from collections import Counter
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from taichi_cloth import garments
from taichi_cloth.garments import (CATEGORIES, DEFAULT_LAYER_GAP, DEFAULT_SPACING, Garment,
                                   garment_outline, garment_params, load_obj, make_garment,
                                   make_square, save_obj)
from taichi_cloth.render import WORKSPACE

COARSE = 0.03                     # m, the coarse spacing the simulator tests use
MARGIN = 0.15                     # m, garments keep this far inside the workspace
TWO_LAYER = tuple(c for c in CATEGORIES if c != "towel")
OPENINGS = {"shirt": 4, "pants": 3, "jumpsuit": 5, "skirt": 2, "dress": 4, "towel": 1}
ASSETS = Path(__file__).resolve().parents[1] / "assets" / "garments"


@lru_cache(maxsize=None)
def garment(category: str, seed: int = 0, spacing: float = DEFAULT_SPACING) -> Garment:
    return make_garment(category, seed=seed, spacing=spacing)


# Independent helpers, so the tests do not trust the code they test.

def faces_per_edge(faces: np.ndarray) -> Counter:
    return Counter(tuple(sorted(edge)) for a, b, c in faces.tolist()
                   for edge in ((a, b), (b, c), (c, a)))


def signed_areas(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (positions[faces[:, k], :2].astype(np.float64) for k in range(3))
    u, v = b - a, c - a
    return 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    return np.array([e for e, n in faces_per_edge(faces).items() if n == 1]).reshape(-1, 2)


def distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point (M, 2), the distance to the nearest segment a[k] -> b[k]."""
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)


def polygon_area(p: np.ndarray) -> float:
    return 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def side_midpoint(side: np.ndarray) -> np.ndarray:
    return side.mean(axis=0) if len(side) == 2 else side[len(side) // 2]


# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("spacing", [DEFAULT_SPACING, COARSE])
@pytest.mark.parametrize("category", CATEGORIES)
def test_mesh_is_manifold_ccw_and_well_shaped(category, spacing):
    g = garment(category, 0, spacing)
    p, f = g.rest_positions, g.faces
    assert p.dtype == np.float32 and p.shape == (g.n_particles, 3)
    assert f.dtype == np.int32 and f.ndim == 2 and f.shape[1] == 3
    assert g.layer.dtype == np.int8 and g.layer.shape == (g.n_particles,)
    assert set(faces_per_edge(f).values()) <= {1, 2}, "an edge in more than two triangles"
    assert len({tuple(sorted(t)) for t in f.tolist()}) == len(f), "a triangle appears twice"
    assert np.array_equal(np.unique(f), np.arange(g.n_particles)), "unused particles"
    # counter-clockwise from +z and not degenerate
    assert signed_areas(p, f).min() > 0.05 * spacing ** 2
    e = g.edges()
    assert np.linalg.norm(p[e[:, 0], :2] - p[e[:, 1], :2], axis=1).min() > 0.3 * spacing
    # flat rest pose: centred, on the table
    centre = (p[:, :2].min(axis=0) + p[:, :2].max(axis=0)) / 2
    assert np.abs(centre).max() < 1e-6 and p[:, 2].min() == 0.0


def test_shirt_has_a_few_thousand_particles():
    assert 2000 <= garment("shirt").n_particles <= 5000
    for category in CATEGORIES:
        assert 1000 <= garment(category).n_particles <= 6000


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 11, 12345])
def test_every_garment_fits_the_workspace(seed):
    for category in CATEGORIES:
        for params in (garment_params(category, seed), garment_params(category, randomize=False)):
            outline = garment_outline(category, params).polygon()
            size = outline.max(axis=0) - outline.min(axis=0)
            assert size.max() <= min(1.0, WORKSPACE - 2 * MARGIN), (category, seed, size)
        if seed < 4:
            p = garment(category, seed, COARSE).rest_positions
            assert np.abs(p[:, :2]).max() <= WORKSPACE / 2 - MARGIN


@pytest.mark.parametrize("spacing", [DEFAULT_SPACING, COARSE])
@pytest.mark.parametrize("category", CATEGORIES)
def test_flat_area_matches_the_outline(category, spacing):
    g = garment(category, 0, spacing)
    exact = polygon_area(garment_outline(category, g.params).polygon())
    assert g.flat_area_exact() == pytest.approx(exact, rel=0.03)
    if category == "towel":
        assert exact == pytest.approx(g.params["side"] ** 2)


@pytest.mark.parametrize("category", TWO_LAYER)
def test_front_and_back_layers_share_one_footprint(category):
    g = garment(category)
    p, f, layer = g.rest_positions, g.faces, g.layer
    assert set(np.unique(layer)) == {0, 1, 2}
    assert np.all(p[layer == 0, 2] == 0.0)
    assert np.allclose(p[layer == 1, 2], DEFAULT_LAYER_GAP)
    assert np.allclose(p[layer == 2, 2], DEFAULT_LAYER_GAP / 2)

    def xy(mask):
        return sorted(map(tuple, p[mask, :2].tolist()))

    def triangles(faces):  # each triangle as its sorted corner coordinates
        return sorted(tuple(sorted(map(tuple, p[t, :2].tolist()))) for t in faces)

    assert xy(layer == 0) == xy(layer == 1)
    # every face lies in one layer, and the back faces cover the same triangles as the front
    face_layers = layer[f]
    back = np.any(face_layers == 0, axis=1)
    assert not np.any(back & np.any(face_layers == 1, axis=1))
    assert back.sum() == (~back).sum()
    assert triangles(f[back]) == triangles(f[~back])


@pytest.mark.parametrize("category", TWO_LAYER)
def test_seams_lie_on_the_outline_and_openings_are_open(category):
    g = garment(category)
    p, layer, spacing = g.rest_positions[:, :2].astype(np.float64), g.layer, g.spacing
    outline = garment_outline(category, g.params)
    polygon = outline.polygon()
    on_outline = distance_to_segments(p, polygon, np.roll(polygon, -1, axis=0)) < 1e-5
    assert on_outline[layer == 2].all(), "a seam vertex off the outline"
    # a vertex of one layer only that lies on the outline must lie on an open side
    open_a = np.concatenate([s[:-1] for s, o in zip(outline.sides, outline.side_open) if o])
    open_b = np.concatenate([s[1:] for s, o in zip(outline.sides, outline.side_open) if o])
    single = on_outline & (layer != 2)
    assert (distance_to_segments(p[single], open_a, open_b) < 1e-5).all()

    edges = boundary_edges(g.faces)
    a, b = p[edges[:, 0]], p[edges[:, 1]]
    edge_layers = layer[edges]
    for side, is_open, name in zip(outline.sides, outline.side_open, outline.side_names):
        m = side_midpoint(side)[None]
        if is_open:  # a boundary edge of each layer runs past the middle of an opening
            for one_layer in (0, 1):
                mine = np.any(edge_layers == one_layer, axis=1)
                assert distance_to_segments(m, a[mine], b[mine])[0] < 0.1 * spacing, name
        else:        # a closed seam joins the layers: no boundary edge near it
            assert distance_to_segments(m, a, b)[0] > 0.5 * spacing, name
    assert len(g.boundary_loops()) == OPENINGS[category]


def test_shirt_neck_has_both_layers_but_side_seam_only_one_vertex():
    g = garment("shirt")
    outline = garment_outline("shirt", g.params)
    sides = dict(zip(outline.side_names, outline.sides))
    neck_centre = sides["neck_right"][-1]          # the lowest point of the neck, x = 0
    assert neck_centre[0] == pytest.approx(0.0, abs=1e-12)
    at = np.linalg.norm(g.rest_positions[:, :2] - neck_centre, axis=1) < 1e-6
    assert sorted(g.layer[at].tolist()) == [0, 1]  # two copies: the neck is open between layers
    armpit = sides["side_right"][0]                # where the sleeve meets the side seam
    at = np.linalg.norm(g.rest_positions[:, :2] - armpit, axis=1) < 1e-6
    assert g.layer[at].tolist() == [2]


def test_towel_is_one_layer_open_all_round():
    g = garment("towel")
    assert np.all(g.layer == 1) and np.all(g.rest_positions[:, 2] == 0.0)
    half = g.params["side"] / 2
    assert 0.25 <= half <= 0.3
    edges = boundary_edges(g.faces)
    ends = g.rest_positions[edges, :2].astype(np.float64)          # (E, 2 ends, xy)
    on_perimeter = np.isclose(np.abs(ends), half, atol=1e-6).any(axis=2).all(axis=1)
    assert on_perimeter.all()
    assert np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1).sum() == pytest.approx(8 * half)
    assert len(g.boundary_loops()) == 1


def test_seeds_change_proportions_and_repeat_exactly():
    for category in CATEGORIES:
        p0, p1 = garment_params(category, 0), garment_params(category, 1)
        assert p0.keys() == p1.keys() and p0 != p1
        assert all(type(v) is float for v in p0.values())
        assert garment_params(category, 7, randomize=False) == garment_params(category, 0,
                                                                              randomize=False)
    first = make_garment("shirt", seed=5, spacing=COARSE)
    again = make_garment("shirt", seed=5, spacing=COARSE)
    other = make_garment("shirt", seed=6, spacing=COARSE)
    assert len(first.digest()) == 64 and first.digest() == again.digest()
    assert np.array_equal(first.layer, again.layer) and first.params == again.params
    assert other.digest() != first.digest()
    nominal = make_garment("pants", seed=3, spacing=COARSE, randomize=False)
    assert nominal.digest() == make_garment("pants", seed=9, spacing=COARSE,
                                            randomize=False).digest()


def test_some_dresses_are_sleeveless():
    sleeves = [garment_params("dress", seed)["sleeve_length"] for seed in range(20)]
    assert 0.0 in sleeves and any(s > 0 for s in sleeves)


def test_edges_and_bending_pairs_of_a_tiny_square():
    #   6 - 7 - 8      diagonals alternate, so all four meet in the centre 4
    #   | / | \ |
    #   3 - 4 - 5
    #   | \ | / |
    #   0 - 1 - 2
    g = make_square(side=1.0, n=3)
    assert g.n_particles == 9 and len(g.faces) == 8 and g.spacing == 0.5
    assert g.edges().tolist() == [[0, 1], [0, 3], [0, 4], [1, 2], [1, 4], [2, 4], [2, 5],
                                  [3, 4], [3, 6], [4, 5], [4, 6], [4, 7], [4, 8], [5, 8],
                                  [6, 7], [7, 8]]
    # interior edges 0-4, 2-4, 4-6, 4-8 (diagonals) and 1-4, 3-4, 4-5, 4-7, each with the two
    # vertices opposite it
    assert g.bending_pairs().tolist() == [[0, 2], [0, 6], [1, 3], [1, 5], [2, 8], [3, 7],
                                          [5, 7], [6, 8]]
    assert g.bending_pairs().dtype == np.int32 and g.edges().dtype == np.int32


def test_bending_pairs_of_a_garment_and_non_manifold_meshes():
    g = garment("shirt", 0, COARSE)
    opposite: dict[tuple[int, int], list[int]] = {}
    for a, b, c in g.faces.tolist():
        for edge, other in (((a, b), c), ((b, c), a), ((c, a), b)):
            opposite.setdefault(tuple(sorted(edge)), []).append(other)
    # one pair per interior edge; the pairs across consecutive seam edges can coincide
    # (front and back copy of the same interior point), and are listed once
    expected = sorted({tuple(sorted(v)) for v in opposite.values() if len(v) == 2})
    assert g.bending_pairs().tolist() == [list(pair) for pair in expected]
    fan = Garment("custom", np.zeros((5, 3)), np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]),
                  np.ones(5), 0.01)
    with pytest.raises(ValueError, match="non-manifold"):
        fan.bending_pairs()


def test_make_square_for_benchmarks():
    g = make_square()
    assert g.n_particles == 64 * 64 and len(g.faces) == 2 * 63 * 63
    assert g.spacing == pytest.approx(0.5 / 63)
    assert np.allclose(np.ptp(g.rest_positions, axis=0), [0.5, 0.5, 0.0])
    assert signed_areas(g.rest_positions, g.faces).min() > 0
    assert np.all(g.layer == 1) and g.category == "square"


def test_obj_round_trip(tmp_path):
    for category in ("shirt", "towel"):
        g = garment(category, 0, COARSE)
        path = tmp_path / f"{category}.obj"
        save_obj(g, path)
        back = load_obj(path, category=category)
        assert back.category == category and np.all(back.layer == 1)
        assert np.array_equal(back.faces, g.faces)
        assert np.abs(back.rest_positions - g.rest_positions).max() <= 1e-6
        e = g.edges()
        median = np.median(np.linalg.norm(g.rest_positions[e[:, 0]] - g.rest_positions[e[:, 1]],
                                          axis=1))
        assert back.spacing == pytest.approx(median, rel=1e-5)


def test_load_obj_reads_polygons_texture_indices_and_moves_the_mesh(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("# a quad and a triangle, off-centre and above the table\n"
                    "mtllib nothing.mtl\no quad\n"
                    "v 1 2 3\nv 3 2 3\nv 3 4 3.5\nv 1 4 3\nvt 0 0\nvn 0 0 1\n"
                    "f 1/1/1 2/1/1 3/1/1 4/1/1\n"
                    "v 2 5 3\nf -3 -2 -1\n")
    g = load_obj(path)
    assert g.category == "custom" and g.n_particles == 5
    assert g.faces.tolist() == [[0, 1, 2], [0, 2, 3], [2, 3, 4]]
    assert np.allclose(g.rest_positions[0], [-1.0, -1.5, 0.0])
    assert np.allclose(g.rest_positions[:, :2].min(axis=0), -g.rest_positions[:, :2].max(axis=0))
    assert g.rest_positions[:, 2].min() == 0.0


@pytest.mark.parametrize("text, problem", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("# nothing\n", "no vertices"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "out of range"),
    ("v 0 zero 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-numeric vertex"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 two 3\n", "non-numeric face"),
    ("v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "three finite coordinates"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "at least 3 vertices"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 2\n", "repeats a vertex"),
])
def test_bad_obj_files_say_what_is_wrong(tmp_path, text, problem):
    path = tmp_path / "broken_mesh.obj"
    path.write_text(text)
    with pytest.raises(ValueError, match=problem) as error:
        load_obj(path)
    assert "broken_mesh.obj" in str(error.value)


def test_missing_obj_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_mesh.obj"):
        load_obj(tmp_path / "no_such_mesh.obj")


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown garment category 'hat'.*shirt.*towel"):
        make_garment("hat")
    with pytest.raises(ValueError, match="spacing"):
        make_garment("shirt", spacing=0.2)
    with pytest.raises(ValueError, match="layer_gap"):
        make_garment("shirt", layer_gap=-0.01)


def test_command_line_writes_one_obj_per_category(tmp_path, capsys):
    garments.main(["--out", str(tmp_path), "--spacing", "0.04"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{c}.obj" for c in CATEGORIES)
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == len(CATEGORIES) and all("particles" in line for line in printed)


@pytest.mark.skipif(not ASSETS.is_dir(), reason="no assets/garments folder")
def test_shipped_assets_are_the_nominal_garments():
    for category in CATEGORIES:
        path = ASSETS / f"{category}.obj"
        if not path.exists():
            pytest.skip(f"{path} not generated")
        nominal = make_garment(category, spacing=garments.ASSET_SPACING, randomize=False)
        shipped = load_obj(path)
        assert np.array_equal(shipped.faces, nominal.faces), category
        assert np.abs(shipped.rest_positions - nominal.rest_positions).max() <= 1e-6, category
    assert sum(p.stat().st_size for p in ASSETS.iterdir()) < 1_000_000
