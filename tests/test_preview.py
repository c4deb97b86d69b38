"""PNG previews (clothcap_torch/viz/preview.py): the depth test of the point splats and the shaded
mesh renderer, on scenes whose image is known."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from clothcap_torch.viz.preview import render_meshes, render_points

RED, BLUE = np.array([255.0, 0, 0]), np.array([0, 0, 255.0])


def _sheet(z: float, step: float = 0.004) -> np.ndarray:
    u, v = np.meshgrid(np.arange(-0.2, 0.2, step), np.arange(-0.2, 0.2, step))
    return np.stack([u.ravel(), v.ravel(), np.full(u.size, z)], 1)


def test_each_pixel_shows_the_nearest_point_that_covers_it():
    # a red sheet in front of a blue one (the view looks at the +Z side: larger z is nearer);
    # the far sheet is denser, so its splats reach pixels the near sheet also covers
    near, far = _sheet(0.1), _sheet(-0.1, step=0.002)
    image = render_points(np.concatenate([far, near]),
                          np.concatenate([np.tile(BLUE, (len(far), 1)),
                                          np.tile(RED, (len(near), 1))]),
                          0.0, size=128, extent=0.25, depth_shading=False)
    inside = image[20:108, 20:108].reshape(-1, 3)
    assert (inside == [255, 0, 0]).all(), "a far point showed through the near sheet"


def test_a_closed_mesh_renders_without_holes_and_is_lit_from_the_viewer_s_upper_left():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    grey = np.full((len(sphere.vertices), 3), 200.0)
    image = render_meshes([(np.asarray(sphere.vertices), np.asarray(sphere.faces), grey)],
                          0.0, size=200, extent=0.5)
    yy, xx = np.mgrid[0:200, 0:200]
    disc = np.hypot(xx - 99.5, yy - 99.5) < 0.95 * 0.4 / 0.5 * 100
    assert (image[disc].sum(1) < 765).all(), "background showed through the sphere"
    brightness = image[..., 0].astype(float)
    upper_left, lower_right = brightness[50:70, 50:70].mean(), brightness[130:150, 130:150].mean()
    assert upper_left > lower_right + 20
    # a quarter turn of the view shows the same sphere, also without holes
    turned = render_meshes([(np.asarray(sphere.vertices), np.asarray(sphere.faces), grey)],
                           math.pi / 2, size=200, extent=0.5)
    assert (turned[disc].sum(1) < 765).all()
