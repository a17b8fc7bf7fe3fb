"""The rendered cameras of ``fsbench synth --cameras`` against the official nuscenes-devkit 1.2.0.

The devkit (in its own virtual environment, tests/helpers/devkit_oracle.py) reads a rendered
world; its script ``camera_geometry.py`` projects every annotation into every camera
(``get_sample_data`` + ``view_points``), casts its own ray through every pixel at the devkit's
boxes and composes ``lidar2img`` from the devkit's transforms. Skipped only where that
environment cannot be built.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsbench.cameras.config import CameraConfig
from fsbench.cameras.reader import read_cameras
from fsbench.synth.config import SynthConfig
from fsbench.synth.sensing import visibility_tokens
from fsbench.synth.writer import write_world
from tests.helpers.devkit_oracle import run_oracle

pytestmark = pytest.mark.oracle

WORLDS = {
    "default": SynthConfig(scenes=2, seed=11, samples_per_scene=5, cameras=CameraConfig(masks=True)),
    "half": SynthConfig(scenes=1, seed=12, samples_per_scene=2, cameras=CameraConfig(scale=0.5, masks=True)),
}


@pytest.fixture(scope="module", params=sorted(WORLDS))
def checked(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
            devkit_python: Path) -> tuple[SynthConfig, Path, dict]:
    config = WORLDS[request.param]
    root = tmp_path_factory.mktemp(f"cameras-{request.param}") / "world"
    write_world(config, root, progress=False, workers=2)
    out = root.parent / "geometry.json"
    run_oracle("camera_geometry.py", root, config.version, out)
    return config, root, json.loads(out.read_text())


def test_every_mask_pixel_is_inside_the_devkit_box_and_is_its_nearest_box(checked: tuple) -> None:
    config, _, geo = checked
    n_images = config.scenes * config.samples_per_scene * 6
    assert len(geo["images"]) == n_images
    assert geo["pixels_checked"] == n_images * config.cameras.width * config.cameras.height
    assert geo["boxes_2d"] > 10 * config.scenes and geo["mask_pixels"] > 0.02 * geo["pixels_checked"]
    # each pixel's square lies within the devkit's projected 2-D box (the spec: 1 px); in fact
    # every pixel centre does
    assert geo["worst_outside_px"] <= 1.0
    assert geo["worst_centre_outside_px"] == 0.0
    # the devkit-frame ray caster finds, at every pixel of every image, the box the mask holds
    assert geo["mismatches"] == 0, [im for im in geo["images"] if im["mismatch_pixels"]][:3]


def test_visibility_tokens_are_the_binned_rendered_fraction(checked: tuple) -> None:
    _, _, geo = checked
    anns = [a for a in geo["annotations"].values() if a["category"] != "static_object.bicycle_rack"]
    hit = np.array([a["hit"] for a in anns])
    mask = np.array([a["mask"] for a in anns])
    assert (mask <= hit).all()
    fraction = np.where(hit > 0, mask / np.maximum(hit, 1), 0.0)
    tokens = np.array([a["visibility"] for a in anns], dtype=object)
    assert list(tokens) == list(visibility_tokens(fraction))
    assert (tokens == "4").sum() > 0 and (tokens == "1").sum() > 0


def test_lidar2img_is_the_devkits_chain_of_transforms(checked: tuple) -> None:
    config, root, geo = checked
    frames = read_cameras(root, config.version)
    where = {tok: (s, c) for (s, c), tok in np.ndenumerate(frames.sample_data_token)}
    worst_matrix, worst_px, n_corners = 0.0, 0.0, 0
    for image in geo["images"]:
        s, c = where[image["sample_data_token"]]
        worst_matrix = max(worst_matrix, float(np.abs(frames.lidar2img[s, c] - np.array(image["lidar2img"])).max()))
        for corners in image["corners"].values():
            if min(corners["depth"]) <= 0.1:
                continue
            homo = np.c_[np.array(corners["lidar"]), np.ones(8)] @ frames.lidar2img[s, c].T
            worst_px = max(worst_px, float(np.abs(homo[:, :2] / homo[:, 2:3] - np.array(corners["pixels"])).max()))
            n_corners += 8
    assert worst_matrix <= 1e-9
    assert n_corners > 100 and worst_px <= 1e-6
