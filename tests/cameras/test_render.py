"""The renderer on hand-built scenes: where a box lands, occlusion, open racks, the ground."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from fsbench.cameras import appearance
from fsbench.cameras.config import CameraConfig
from fsbench.cameras.geometry import camera_rotation, pose_matrix
from fsbench.cameras.render import (
    Boxes,
    SceneViews,
    camera_model,
    check_level,
    mask_file,
    pixel_rays,
    render_image,
    render_scene,
    scene_lighting,
    textured_ground,
)
from fsbench.cameras.scenery import ROAD, ClassRaster, Ground
from fsbench.geometry import quaternion_to_matrix, yaw_to_quaternion

W, H = 160, 90
K = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]])
CAMERA2EGO = pose_matrix(np.array([0.0, 0.0, 1.5]), camera_rotation(np.array([0.0]))[0])  # 1.5 m up, looking ahead


def _ground() -> Ground:
    road = ClassRaster(np.full((100, 100), ROAD, np.uint8), (-50.0, -50.0), 1.0)
    return Ground(fine=road, coarse=road)


def _light() -> object:
    return scene_lighting(np.random.default_rng(0))


def _boxes(centres: list, sizes: list, categories: list, yaws: list | None = None) -> Boxes:
    yaws = yaws or [0.0] * len(centres)
    size = np.array(sizes, float)  # (w, l, h)
    cats = np.array(categories, dtype=object)
    style = appearance.style_of(cats)
    colours = np.stack([appearance.instance_colours(np.random.default_rng(len(c)), style[i:i + 1], cats[i:i + 1])[0]
                        for i, c in enumerate(categories)])  # a colour of its own per category
    return Boxes(centre=np.array(centres, float), half=size[:, [1, 0, 2]] / 2,
                 rotation=quaternion_to_matrix(yaw_to_quaternion(np.array(yaws))), style=style,
                 colours=colours, rider=np.zeros(len(cats), bool))


def _render(boxes: Boxes, ego: np.ndarray | None = None):
    light = _light()
    camera = camera_model(K, W, H, CAMERA2EGO, light)
    return render_image(camera, np.eye(4) if ego is None else ego, boxes, textured_ground(_ground(), light), light)


def test_pixel_rays_go_through_the_pixel_centres() -> None:
    rays = pixel_rays(K, W, H)
    assert rays.shape == (W * H, 3)
    assert np.allclose(rays[0], [(0.5 - 80) / 100, (0.5 - 45) / 100, 1.0])
    assert np.allclose(rays[W + 2], [(2.5 - 80) / 100, (1.5 - 45) / 100, 1.0])


def test_a_box_ahead_covers_the_pixels_whose_centres_see_its_front_face() -> None:
    # a 2 m cube 9 m ahead of the camera: its front face spans u in 80 -+ 100 / 9 and, from z = 0
    # to 2 m (0.5 m above and 1.5 m below the camera), v in [45 - 50 / 9, 45 + 150 / 9]
    img = _render(_boxes([[10.0, 0.0, 1.0]], [[2.0, 2.0, 2.0]], ["vehicle.car"]))
    expected = np.zeros((H, W), np.int32)
    u, v = np.arange(W) + 0.5, np.arange(H) + 0.5
    expected[np.ix_((v >= 45 - 50 / 9) & (v <= 45 + 150 / 9), (u >= 80 - 100 / 9) & (u <= 80 + 100 / 9))] = 1
    assert np.array_equal(img.label, expected)
    assert img.unoccluded.tolist() == img.visible.tolist() == [int(expected.sum())] == [22 * 23]
    assert img.rgb.shape == (H, W, 3) and img.rgb.dtype == np.uint8


def test_a_nearer_box_hides_the_part_of_a_farther_one_behind_it() -> None:
    near = ([10.0, 0.0, 1.0], [2.0, 2.0, 2.0], "vehicle.car")
    far = ([20.0, 1.0, 2.0], [4.0, 4.0, 4.0], "vehicle.truck")
    both = _render(_boxes([near[0], far[0]], [near[1], far[1]], [near[2], far[2]]))
    alone = [_render(_boxes([b[0]], [b[1]], [b[2]])) for b in (near, far)]
    overlap = int(((alone[0].label > 0) & (alone[1].label > 0)).sum())
    assert overlap > 50
    assert both.unoccluded.tolist() == [alone[0].visible[0], alone[1].visible[0]]
    assert both.visible.tolist() == [alone[0].visible[0], alone[1].visible[0] - overlap]
    assert np.array_equal(both.label == 1, alone[0].label == 1)
    # the order of the boxes changes nothing but the labels
    swapped = _render(_boxes([far[0], near[0]], [far[1], near[1]], [far[2], near[2]]))
    assert np.array_equal(swapped.rgb, both.rgb)
    assert np.array_equal(np.choose(swapped.label, [0, 2, 1]), both.label)


def test_a_rack_is_an_open_frame_and_hides_only_its_bars() -> None:
    rack = ([8.0, 0.0, 0.6], [1.6, 5.0, 1.2], "static_object.bicycle_rack", np.pi / 2)  # its length across the view
    bike = ([8.6, 0.0, 0.55], [0.6, 1.7, 1.1], "vehicle.bicycle", 0.0)
    alone = _render(_boxes([bike[0]], [bike[1]], [bike[2]], [bike[3]]))
    both = _render(_boxes([rack[0], bike[0]], [rack[1], bike[1]], [rack[2], bike[2]], [rack[3], bike[3]]))
    assert 0 < both.visible[1] < alone.visible[0]  # seen through the gaps between the posts
    solid = _render(_boxes([rack[0]], [rack[1]], ["movable_object.debris"], [rack[3]]))  # the same box, closed
    assert 0 < both.unoccluded[0] < 0.6 * solid.unoccluded[0]
    assert both.visible[0] > 0


def test_the_ground_shows_below_the_horizon_and_the_sky_above() -> None:
    img = _render(_boxes([[0.0, 40.0, 0.5]], [[1.0, 1.0, 1.0]], ["movable_object.debris"]))
    assert img.label.max() == 0  # the box is beside the camera, out of view
    sky, ground = img.rgb[:40].reshape(-1, 3).astype(float), img.rgb[50:].reshape(-1, 3).astype(float)
    assert sky[:, 2].mean() > sky[:, 0].mean()  # blue above
    assert abs(ground.mean() - sky.mean()) > 20


def test_only_a_level_ego_on_the_ground_is_drawn() -> None:
    check_level(np.eye(4)[None])
    tilted = pose_matrix(np.zeros(3), np.array([np.cos(0.05), np.sin(0.05), 0.0, 0.0]))
    with pytest.raises(ValueError, match="level ego"):
        check_level(tilted[None])
    lifted = pose_matrix(np.array([0.0, 0.0, 0.3]), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="height"):
        check_level(lifted[None])


def test_mask_file_names() -> None:
    assert mask_file("samples/CAM_BACK/n008__CAM_BACK__15.jpg") == "masks/CAM_BACK/n008__CAM_BACK__15.png"
    with pytest.raises(ValueError, match="samples/<channel>/<file>"):
        mask_file("sweeps/CAM_BACK/x.jpg")


def _views() -> SceneViews:
    ego = np.stack([pose_matrix(np.array([x, 0.0, 0.0]), np.array([1.0, 0, 0, 0])) for x in (0.0, 1.0)])
    return SceneViews(
        channels=("CAM_FRONT",), width=W, height=H, intrinsic=K[None], camera2ego=CAMERA2EGO[None],
        ego2global=ego[:, None], image_files=[["samples/CAM_FRONT/a.jpg"], ["samples/CAM_FRONT/b.jpg"]],
        box_sample=np.array([1, 0, 1]), box_centre=np.array([[10.0, 0, 1], [12.0, 2, 1], [20.0, 0, 2]]),
        box_size=np.array([[2.0, 2, 2], [2, 4, 2], [3, 3, 4]]), box_rotation=np.tile([1.0, 0, 0, 0], (3, 1)),
        box_category=np.array(["vehicle.car", "vehicle.car", "vehicle.bus.rigid"], dtype=object),
        box_instance=np.array([0, 1, 2]), box_rider=np.zeros(3, bool))


def test_render_scene_writes_jpegs_and_16_bit_masks_numbered_within_each_sample() -> None:
    config = CameraConfig(scale=0.1, masks=True)
    out = render_scene(_views(), _ground(), np.random.default_rng(3), config)
    again = render_scene(_views(), _ground(), np.random.default_rng(3), config)
    assert out.files == again.files  # same seed, same bytes
    names = [name for name, _ in out.files]
    assert names == ["samples/CAM_FRONT/a.jpg", "samples/CAM_FRONT/b.jpg", "masks/CAM_FRONT/a.png",
                     "masks/CAM_FRONT/b.png"]
    files = dict(out.files)
    assert files["samples/CAM_FRONT/a.jpg"][:2] == b"\xff\xd8"
    masks = [np.asarray(Image.open(io.BytesIO(files[f"masks/CAM_FRONT/{n}.png"]))) for n in "ab"]
    assert Image.open(io.BytesIO(files["masks/CAM_FRONT/a.png"])).mode == "I;16"
    # sample 0 holds box 1 only (value 1); sample 1 boxes 0 and 2 (values 1 and 2, the car hides part of the bus)
    assert set(np.unique(masks[0])) == {0, 1} and set(np.unique(masks[1])) == {0, 1, 2}
    assert out.visible.tolist() == [int((masks[1] == 1).sum()), int((masks[0] == 1).sum()), int((masks[1] == 2).sum())]
    assert 0 < out.visible_fraction[2] < 1 and out.visible_fraction[0] == 1.0
