"""mvsa.classical_contacts: a face without seeds gets its plane through the line where it meets a seeded face."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvsa.camera import camera_rays
from mvsa.classical import ClassicalConfig, complete_depth, oriented_bases
from mvsa.classical_contacts import contact_planes
from mvsa.geometry import look_at
from mvsa_splat.captures.synthetic.scenes import SceneBuilder
from test_classical import _edge_sweep, _inputs, _tau, _views


def _plane_theta(pose: np.ndarray, normal, offset: float) -> torch.Tensor:
    """theta (1 / z = theta . [x, y, 1]) of the world plane ``normal . X = offset`` in the camera ``pose``."""
    R, t = pose[:3, :3], pose[:3, 3]
    return torch.from_numpy(R.T @ np.asarray(normal, float) / (offset - float(np.asarray(normal, float) @ t)))


def test_contact_planes_pass_through_the_shared_line_and_skip_vertical_corners():
    """A floor (segment 0) below a wall (segment 1, the plane y = 1) and a second wall (segment 2, x = 1) beside
    it: the floor's horizontal contact plane is z = 0; wall 2 meets wall 1 along a vertical line, which fixes no
    horizontal plane, and the vertical fit through it only gives back wall 1's own plane (already a neighbour's
    candidate): wall 2 gets no contact plane."""
    pose = look_at(np.array([0.2, -2.0, 1.2]), np.array([0.3, 1.0, 0.5]))
    h, w = 192, 256
    K = torch.tensor([[200.0, 0, w / 2], [0, 200.0, h / 2], [0, 0, 1]], dtype=torch.float64)
    rays = camera_rays(K, h, w)
    theta = torch.stack([_plane_theta(pose, [0, 0, 1], 0.0), _plane_theta(pose, [0, 1, 0], 1.0),
                         _plane_theta(pose, [1, 0, 0], 1.0)])  # truth of the three faces
    rho = torch.einsum("pk,hwk->phw", theta, rays)
    depth = torch.where(rho > 0, 1.0 / rho.clamp_min(1e-12), torch.full_like(rho, float("inf")))
    segments = depth.argmin(0)  # the nearest face at each pixel
    assert all(int((segments == s).sum()) > 100 for s in range(3))
    planes = torch.where(segments == 0, -1, segments)  # the floor has no plane of its own; the walls have theirs
    down = torch.from_numpy(pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]))
    (horizontal, h_support), (vertical, v_support) = contact_planes(
        rays, segments, planes, theta, oriented_bases(down, ("horizontal", "vertical")), 0.03, 8, 32,
        torch.Generator().manual_seed(0))
    assert int(h_support[0]) > 12
    # the boundary points lie within a pixel or so of the true line (between the two faces' pixel centres; a
    # pixel is 0.5 % of the floor's depth here)
    floor_rho = rho[0][segments == 0]
    fitted_rho = torch.einsum("k,nk->n", horizontal[0], rays[segments == 0])
    assert float(((fitted_rho - floor_rho) / floor_rho).abs().max()) < 0.005
    assert int(h_support[2]) == 0 and int(v_support[2]) == 0
    # x37: the same planes / 37
    (horizontal37, _), _ = contact_planes(rays, segments, planes, theta / 37.0,
                                          oriented_bases(down, ("horizontal", "vertical")), 0.03, 8, 32,
                                          torch.Generator().manual_seed(0))
    np.testing.assert_allclose(horizontal37[0].numpy(), horizontal[0].numpy() / 37.0, rtol=1e-9)


def test_no_contact_plane_from_a_neighbour_of_that_orientation():
    """A backdrop (segment 1, the wall y = 2, no plane) seen above a table top (segment 0, z = 0.7 for y < 1, its
    plane tilted by 3 degrees as a noisy fit is): the horizontal plane through the table's rim is the table's own
    plane again, wrong for the backdrop across that occluding edge; with ``parallel_angle`` it is no candidate,
    while a floor's contact plane with a wall (the wall is vertical) is kept."""
    pose = look_at(np.array([0.0, -1.5, 1.5]), np.array([0.0, 1.5, 0.7]))
    h, w = 160, 200
    K = torch.tensor([[180.0, 0, w / 2], [0, 180.0, h / 2], [0, 0, 1]], dtype=torch.float64)
    rays = camera_rays(K, h, w)
    tilt = np.radians(3.0)
    table = _plane_theta(pose, [0, np.sin(tilt), np.cos(tilt)], 0.7 * np.cos(tilt))
    wall = _plane_theta(pose, [0, 1, 0], 2.0)
    rho_table, rho_wall = (torch.einsum("k,hwk->hw", t, rays) for t in (table, wall))
    R, t = pose[:3, :3], pose[:3, 3]
    world_y = t[1] + torch.einsum("k,hwk->hw", torch.from_numpy(R[1]), rays) / rho_table.clamp_min(1e-12)
    on_table = (rho_table > 0) & (world_y < 1.0)
    segments = torch.where(on_table, 0, 1)
    assert int(on_table.sum()) > 2000 and int((~on_table).sum()) > 2000 and bool((rho_wall > 0).all())
    planes = torch.where(segments == 0, 0, -1)
    theta = torch.stack([table, wall])
    down = torch.from_numpy(pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]))
    bases = oriented_bases(down, ("horizontal",))
    ((_, without),) = contact_planes(rays, segments, planes, theta, bases, 0.03, 8, 32,
                                     torch.Generator().manual_seed(0))
    ((_, with_test),) = contact_planes(rays, segments, planes, theta, bases, 0.03, 8, 32,
                                       torch.Generator().manual_seed(0), parallel_angle=10.0)
    assert int(without[1]) > 12 and int(with_test[1]) == 0
    # the floor below a wall keeps its contact plane: the wall's normal is 90 degrees from the horizontal's
    planes = torch.where(segments == 1, 1, -1)
    ((_, floor_support),) = contact_planes(rays, segments, planes, theta, bases, 0.03, 8, 32,
                                           torch.Generator().manual_seed(0), parallel_angle=10.0)
    assert int(floor_support[0]) > 12

def _wall_and_floor_scene():
    b = SceneBuilder()
    b.quad([-4, 3, 0], [4, 3, 0], [4, 3, 3], [-4, 3, 3], b.material("plaster_blue", 1.0))  # back wall, facing -y
    b.quad([-4, -3, 0], [4, -3, 0], [4, 3, 0], [-4, 3, 0], b.material("wood", 1.0))  # floor
    b.poster([-0.8, 2.99, 1.4], [0, -1, 0], 0.8, 1.0, b.material("plaster_green", 1.0))  # its sides seed the wall
    b.poster([0.9, 2.99, 1.2], [0, -1, 0], 0.6, 0.9, b.material("brick", 1.0))
    return b.build("wall_and_floor")


@pytest.mark.parametrize("contacts", [(), ("horizontal",)])
def test_a_floor_without_seeds_takes_the_plane_through_the_wall_it_meets(contacts):
    """No confident depth anywhere on the floor (a sideways camera cannot measure the floor-wall line; here
    the floor's seeds are removed): without contact planes the floor has no plane of its own and takes a wrong
    one; with them, it gets z = 0 through its line with the wall, whose plane its posters' edges give."""
    eyes = [[-0.9, -2.5, 1.6], [-0.3, -2.6, 1.7], [0.4, -2.5, 1.5], [1.0, -2.4, 1.7]]
    K, views = _views(_wall_and_floor_scene(), eyes, [0.0, 3.0, 0.9])
    config = ClassicalConfig(contact_planes=contacts)
    truth = torch.from_numpy(views[0][1]).double()
    image = torch.from_numpy(views[0][0]).permute(2, 0, 1).float() / 255.0
    depth, score, _ = _edge_sweep(image, truth, config)
    pose = views[0][2]
    rays = camera_rays(torch.from_numpy(K), *truth.shape)
    world = (rays * truth[..., None]) @ torch.from_numpy(pose[:3, :3]).T + torch.from_numpy(pose[:3, 3])
    floor = (truth > 0) & (world[..., 2].abs() < 1e-3)
    assert floor.float().mean() > 0.2
    score = torch.where(floor, torch.zeros_like(score), score)  # no seed on the floor
    out = complete_depth(_inputs(K, views, depth, score, oriented=True), config)
    floor_tau = _tau(out["depth"].double(), truth, floor)
    if contacts:
        assert floor_tau > 0.9
    else:
        assert floor_tau < 0.5
