"""The observation-aligned action space: one geometry for warping and decoding, pinned down."""
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from policy.maps import ActionMapConfig, ActionMaps, SpatialActions, observation_tensors
from taichi_cloth.sim import SimConfig

RES = 64
CONFIG = ActionMapConfig(rotations=8, scales=(1.0, 2.0, 3.0), place_pixels=5, margin=4, adaptive=False,
                         fling_pixels=4)


def one_hot(row, col, res=RES):
    image = torch.zeros(1, 1, res, res)
    image[0, 0, row, col] = 1.0
    return image


def full_mask(res=RES):
    return torch.ones(1, res, res, dtype=torch.bool)


def test_one_hot_pixel_decodes_to_its_world_point():
    maps = ActionMaps(CONFIG, RES)
    for row, col in [(30, 33), (25, 40), (36, 28)]:
        views = maps.views(one_hot(row, col), full_mask())
        target = np.array(maps.camera.pixel_to_world(row, col))
        for r in range(CONFIG.rotations):
            for s, scale in enumerate(CONFIG.scales):
                flat = views.images[0, r, s, 0].flatten()
                if flat.max() == 0:
                    continue  # a zoomed-out view may step over a single pixel
                best = int(flat.argmax())
                index = ((r * len(CONFIG.scales) + s) * RES * RES) + best
                world = maps.decode(torch.tensor([index]), views)[0]
                # the brightest view pixel is the view sample nearest the one-hot pixel
                error = np.linalg.norm(world[:2] - target) / maps.camera.pixel_size
                assert error <= 0.5 * math.sqrt(2) * scale + 1e-9, (r, s, error)
        assert views.images[0, :, 0, 0].amax(dim=(1, 2)).min() > 0.2  # scale 1 sees it in every turn


def test_rotation_direction_and_place_distance_are_pinned():
    maps = ActionMaps(CONFIG, RES)
    views = maps.views(torch.zeros(1, 4, RES, RES), full_mask())
    centre = RES // 2
    for r in range(CONFIG.rotations):
        for s, scale in enumerate(CONFIG.scales):
            index = ((r * len(CONFIG.scales) + s) * RES + centre) * RES + centre
            if not views.valid[0, r, s, centre, centre]:
                continue
            pick_x, pick_y, place_x, place_y = maps.decode(torch.tensor([index]), views)[0]
            angle = math.atan2(place_y - pick_y, place_x - pick_x) % (2 * math.pi)
            assert angle == pytest.approx(2 * math.pi * r / CONFIG.rotations, abs=1e-9)
            distance = math.hypot(place_x - pick_x, place_y - pick_y)
            assert distance == pytest.approx(CONFIG.place_pixels * maps.camera.pixel_size * scale, rel=1e-9)
    # rotation 2 of 8 is a quarter turn counter-clockwise: the place is straight up (+y) the table
    assert 2 * math.pi * 2 / CONFIG.rotations == pytest.approx(math.pi / 2)


def test_fling_grasps_are_pinned():
    """A fling pixel's two grasps lie fling_pixels view pixels either side of it, on a line turned
    pi r / R: the R rotations span a half turn."""
    maps = ActionMaps(CONFIG, RES, primitive="fling")
    views = maps.views(torch.zeros(1, 4, RES, RES), full_mask())
    centre = RES // 2
    checked = 0
    for r in range(CONFIG.rotations):
        for s, scale in enumerate(CONFIG.scales):
            index = ((r * len(CONFIG.scales) + s) * RES + centre) * RES + centre
            if not views.valid[0, r, s, centre, centre]:
                continue
            x1, y1, x2, y2 = maps.decode(torch.tensor([index]), views)[0]
            angle = math.atan2(y2 - y1, x2 - x1) % (2 * math.pi)
            assert angle == pytest.approx(math.pi * r / CONFIG.rotations, abs=1e-9)
            width = math.hypot(x2 - x1, y2 - y1)
            assert width == pytest.approx(2 * CONFIG.fling_pixels * maps.camera.pixel_size * scale, rel=1e-9)
            row, col = maps.view_to_image(views.theta[0, r, s], torch.tensor(centre), torch.tensor(centre))
            middle = maps.camera.pixel_to_world(float(row), float(col))  # the grasps straddle their pixel
            np.testing.assert_allclose([(x1 + x2) / 2, (y1 + y2) / 2], middle, atol=1e-12)
            checked += 1
    assert checked >= CONFIG.rotations


def test_fling_is_valid_where_both_grasps_are_on_cloth():
    maps = ActionMaps(CONFIG, RES, primitive="fling")
    mask = torch.zeros(1, RES, RES, dtype=torch.bool)
    mask[0, 14:50, 20:44] = True
    views = maps.views(torch.zeros(1, 4, RES, RES), mask)
    indices = torch.nonzero(views.valid[0].flatten())[:, 0]
    assert len(indices) > 0
    world = maps.decode(indices, _repeat(views, len(indices)))
    for k in (0, 2):
        rows, cols = maps.camera.world_to_pixel(world[:, k], world[:, k + 1])
        assert mask[0, np.rint(rows).astype(int), np.rint(cols).astype(int)].all()  # both grasps on cloth
    centre_on_cloth = ActionMaps(CONFIG, RES).views(torch.zeros(1, 4, RES, RES), mask).valid[0]
    assert (centre_on_cloth & ~views.valid[0]).any(), "a centre on cloth with a grasp off it is no fling"
    with pytest.raises(ValueError, match="primitive must be one of"):
        ActionMaps(CONFIG, RES, primitive="throw")
    with pytest.raises(ValueError, match="fling_pixels"):
        ActionMapConfig(fling_pixels=0)


def test_quarter_turn_view_is_the_image_rotated():
    maps = ActionMaps(CONFIG, RES)
    image = torch.rand(1, 1, RES, RES, generator=torch.Generator().manual_seed(0))
    views = maps.views(image, full_mask())
    quarter = views.images[0, 2, 0, 0]  # 90 degrees, scale 1: samples fall on pixel centres
    rows, cols = torch.meshgrid(torch.arange(RES), torch.arange(RES), indexing="ij")
    src_r, src_c = maps.view_to_image(views.theta[0, 2, 0], rows, cols)
    src_r, src_c = src_r.round().long(), src_c.round().long()
    inside = (src_r >= 0) & (src_r < RES) & (src_c >= 0) & (src_c < RES)
    torch.testing.assert_close(quarter[inside], image[0, 0][src_r[inside], src_c[inside]])
    # the view's +x axis is the image's "up": one step right in the view is one row up in the image
    r0, c0 = maps.view_to_image(views.theta[0, 2, 0], torch.tensor(10), torch.tensor(10))
    r1, c1 = maps.view_to_image(views.theta[0, 2, 0], torch.tensor(10), torch.tensor(11))
    assert float(r1 - r0) == pytest.approx(-1.0) and float(c1 - c0) == pytest.approx(0.0, abs=1e-9)


def test_valid_mask_rules():
    maps = ActionMaps(CONFIG, RES)
    mask = torch.zeros(1, RES, RES, dtype=torch.bool)
    mask[0, 20:44, 24:40] = True
    views = maps.views(torch.zeros(1, 4, RES, RES), mask)
    valid = views.valid[0]
    assert valid.any()
    indices = torch.nonzero(valid.flatten())[:, 0]
    world = maps.decode(indices, _repeat(views, len(indices)))
    half = maps.camera.workspace / 2 - CONFIG.margin * maps.camera.pixel_size
    assert np.abs(world).max() <= half + 0.5 * maps.camera.pixel_size + 1e-9
    rows, cols = maps.camera.world_to_pixel(world[:, 0], world[:, 1])
    assert mask[0, np.rint(rows).astype(int), np.rint(cols).astype(int)].all()  # every pick on cloth
    off_cloth = ((0 * len(CONFIG.scales) + 0) * RES + 5) * RES + 5
    with pytest.raises(ValueError, match="not a valid action"):
        maps.decode(torch.tensor([off_cloth]), views)
    with pytest.raises(ValueError, match="out of range"):
        maps.decode(torch.tensor([maps.n_actions]), views)
    empty = maps.views(torch.zeros(1, 4, RES, RES), torch.zeros(1, RES, RES, dtype=torch.bool))
    assert not empty.valid.any()


def _repeat(views, n):
    from policy.maps import Views
    return Views(views.images.expand(n, *views.images.shape[1:]), views.valid.expand(n, *views.valid.shape[1:]),
                 views.theta.expand(n, *views.theta.shape[1:]))


def test_adaptive_factor_zooms_in_on_small_cloth():
    maps = ActionMaps(ActionMapConfig(rotations=4, scales=(1.0, 2.0), margin=4, place_pixels=5), RES)
    small = torch.zeros(2, RES, RES, dtype=torch.bool)
    small[0, 30:38, 28:34] = True   # extent 8 px
    small[1, 2:62, 10:20] = True    # extent 60 px
    factor = maps.adaptive_factor(small)
    assert factor.tolist() == pytest.approx([1.5 * 8 / RES, 1.0])
    views = maps.views(torch.zeros(2, 4, RES, RES), small)
    zoom = torch.hypot(views.theta[..., 0, 0], views.theta[..., 1, 0])  # the length of theta's first column
    assert zoom[0, 0].tolist() == pytest.approx([1.5 * 8 / RES, 3 * 8 / RES])


def test_bad_inputs():
    with pytest.raises(ValueError, match="rotations"):
        ActionMapConfig(rotations=0)
    with pytest.raises(ValueError, match="margin"):
        ActionMaps(ActionMapConfig(margin=40), RES)
    maps = ActionMaps(CONFIG, RES)
    with pytest.raises(ValueError, match="expected images"):
        maps.views(torch.zeros(1, 4, 32, 32), full_mask(32))


def test_spatial_wrapper(tmp_path):
    from taichi_cloth.garments import make_garment
    from taichi_cloth.tasks import generate_tasks
    import taichi_cloth  # noqa: F401  (registers ClothUnfoldSpatial-v0)

    path = tmp_path / "towel.npz"
    generate_tasks(make_garment("towel", seed=0, spacing=0.05), n=1, seed=0, batch=1).save(path)
    env = gym.make("ClothUnfoldSpatial-v0", category="towel", tasks=str(path), resolution=RES,
                   maps=CONFIG)
    obs, info = env.reset(seed=0)
    mask = obs["action_mask"]
    assert mask.shape == (CONFIG.rotations * len(CONFIG.scales) * RES * RES,)
    assert mask.dtype == np.int8 and mask.any() and env.action_space.n == mask.size
    # a valid pick is on a cloth pixel; on this coarse towel (5 cm spacing) not every cloth pixel
    # lies within the 2 cm grasp radius of a particle, so take the first valid index from the
    # middle on whose pick point does
    maps = ActionMaps(CONFIG, RES)
    views = maps.views(*observation_tensors(obs))
    particles = env.unwrapped.positions()[:, :2]
    valid = np.flatnonzero(mask)
    for index in np.roll(valid, -(len(valid) // 2))[:200].tolist():
        expected = maps.decode(torch.tensor([index]), views)[0]
        if np.linalg.norm(particles - expected[:2], axis=1).min() < 0.9 * SimConfig().grasp_radius:
            break
    else:
        pytest.fail("no valid pick near a particle")
    obs, reward, terminated, truncated, info = env.step(index)
    np.testing.assert_allclose(info["action_metres"], expected, rtol=1e-6)
    assert info["grasped"]
    with pytest.raises(ValueError, match="not a valid action|must be an integer"):
        env.step(int(np.flatnonzero(obs["action_mask"] == 0)[0]))
    assert isinstance(env.unwrapped, gym.Env) and not isinstance(env.unwrapped, SpatialActions)
    np.testing.assert_array_equal(env.get_wrapper_attr("action_masks")(), obs["action_mask"] == 1)
    with pytest.raises(ValueError, match="action_scale='metres'"):  # its actions are indices, not unit boxes
        gym.make("ClothUnfoldSpatial-v0", category="towel", tasks=str(path), resolution=RES, maps=CONFIG,
                 action_scale="unit")


def test_spatial_wrapper_with_both_primitives(tmp_path):
    """Place maps, then fling maps: an index in the second half flings its two decoded grasps."""
    from taichi_cloth.garments import make_garment
    from taichi_cloth.tasks import generate_tasks
    import taichi_cloth  # noqa: F401

    path = tmp_path / "towel.npz"
    generate_tasks(make_garment("towel", seed=0, spacing=0.05), n=1, seed=0, batch=1).save(path)
    env = gym.make("ClothUnfoldSpatial-v0", category="towel", tasks=str(path), resolution=RES, maps=CONFIG,
                   primitives=("place", "fling"))
    obs, info = env.reset(seed=0)
    wrapper = env.get_wrapper_attr("maps_of")
    per = wrapper["place"].n_actions
    assert env.action_space.n == 2 * per and obs["action_mask"].shape == (2 * per,)
    images, mask = observation_tensors(obs)
    for k, name in enumerate(("place", "fling")):
        np.testing.assert_array_equal(obs["action_mask"][k * per:(k + 1) * per],
                                      wrapper[name].views(images, mask).flat_valid[0].numpy())
    fling_views = wrapper["fling"].views(images, mask)
    index = int(np.flatnonzero(fling_views.flat_valid[0].numpy())[0])
    expected = wrapper["fling"].decode(torch.tensor([index]), fling_views)[0]
    obs, reward, terminated, truncated, info = env.step(per + index)
    assert info["primitive"] == "fling"
    np.testing.assert_allclose(info["action_metres"], expected, rtol=1e-6)
    with pytest.raises(ValueError, match="must be an integer"):
        env.step(2 * per)


def test_single_views_match_the_full_set():
    maps = ActionMaps(CONFIG, RES)
    images = torch.rand(3, 4, RES, RES, generator=torch.Generator().manual_seed(1))
    mask = torch.zeros(3, RES, RES, dtype=torch.bool)
    mask[:, 10:50, 20:30] = True
    views = maps.views(images, mask)
    rotation, scale = torch.tensor([0, 3, 7]), torch.tensor([2, 0, 1])
    single = maps.views_at(images, mask, rotation, scale)
    torch.testing.assert_close(single, views.images[torch.arange(3), rotation, scale])
    kept = views.select(np.array([False, True, True]))
    assert kept.images.shape[0] == 2 and torch.equal(kept.valid[0], views.valid[1])


def test_primitive_maps_are_each_primitives_maps_in_turn():
    """PrimitiveMaps (Cloth Funnels' action space): index i of the second primitive's block is
    index i of its own ActionMaps; its executed views are those maps' views, with the head of the
    primitive; a UNet with one head per primitive scores each block with its own head."""
    from policy.agent import action_scores
    from policy.maps import MultiViews, PrimitiveMaps, make_maps
    from policy.unet import UNet, UNetConfig
    maps = make_maps(CONFIG, RES, primitives=("place", "fling"))
    place, fling = ActionMaps(CONFIG, RES), ActionMaps(CONFIG, RES, primitive="fling")
    assert isinstance(maps, PrimitiveMaps) and maps.n_actions == place.n_actions + fling.n_actions
    torch.manual_seed(0)
    images = torch.rand(2, 4, RES, RES)
    mask = torch.zeros(2, RES, RES, dtype=torch.bool)
    mask[:, 16:48, 12:52] = True
    views = maps.views(images, mask)
    assert isinstance(views, MultiViews)
    torch.testing.assert_close(views.flat_valid, torch.cat([place.views(images, mask).flat_valid,
                                                            fling.views(images, mask).flat_valid], dim=1), rtol=0, atol=0)
    valid = [torch.nonzero(v.flat_valid[0])[:, 0] for v in views.per_primitive]
    picks = torch.tensor([int(valid[0][5]), place.n_actions + int(valid[1][7])])
    kinds, world = maps.decode_actions(picks, views)
    np.testing.assert_array_equal(kinds, [0, 1])
    np.testing.assert_array_equal(world[0], place.decode(picks[:1], place.views(images[:1], mask[:1]))[0])
    np.testing.assert_array_equal(world[1], fling.decode(picks[1:] - place.n_actions, fling.views(images[1:], mask[1:]))[0])
    executed, head, row, col = maps.executed_views(images, mask, picks)
    np.testing.assert_array_equal(head.numpy(), [0, 1])
    for b, (single, index) in enumerate(((place, picks[0]), (fling, picks[1] - place.n_actions))):
        r, s, rr, cc = single.unravel(index[None])
        torch.testing.assert_close(executed[b:b + 1], single.views_at(images[b:b + 1], mask[b:b + 1], r, s), rtol=0, atol=0)
        assert (int(row[b]), int(col[b])) == (int(rr), int(cc))
    unet = UNet(UNetConfig(width=4, depth=2, heads=2)).eval()
    with torch.no_grad():
        scores = action_scores(unet, views)
        for k, v in enumerate(views.per_primitive):
            own = unet(v.images.flatten(0, 2))[:, k].reshape(2, -1)
            block = scores[:, maps.starts[k]:maps.starts[k + 1]]
            torch.testing.assert_close(block, own, rtol=0, atol=0)
    with pytest.raises(ValueError, match="out of range"):
        maps.split(torch.tensor([maps.n_actions]))
    with pytest.raises(ValueError, match="not a valid action"):
        maps.decode_actions(torch.tensor([place.n_actions, 0]), views)
    with pytest.raises(ValueError, match="two or more distinct primitives"):
        PrimitiveMaps(CONFIG, RES, primitives=("fling",))
