"""Ray refinement: a textured plane seen from two or three cameras; the clicked point's depth comes back exactly."""
import cv2
import numpy as np

from robot.geometry.ray_refine import refine_on_ray
from robot.geometry.frames import look_at
from robot.geometry.triangulate import project, projection_matrix

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def render_plane(T, texture, size_m=0.3):
    """A textured square on the table (z = 0, centred at (0.5, 0)) seen by a camera at T: float grey image."""
    h, w = texture.shape
    corners = np.array([[0.5 - size_m / 2, -size_m / 2, 0], [0.5 + size_m / 2, -size_m / 2, 0],
                        [0.5 + size_m / 2, size_m / 2, 0], [0.5 - size_m / 2, size_m / 2, 0]])
    uv = project(projection_matrix(K, T), corners).astype(np.float32)
    H = cv2.getPerspectiveTransform(np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]), uv)
    return cv2.warpPerspective(texture, H, (640, 480), flags=cv2.INTER_LINEAR)


def test_depth_on_a_textured_plane_seen_from_several_views():
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0)
    centre = np.array([0.5, 0.0, 0.0])
    Ts = [look_at(centre + 0.45 * np.array([np.cos(a) * np.cos(0.9), np.sin(a) * np.cos(0.9), np.sin(0.9)]), centre)
          for a in (np.pi, np.pi - 0.45, np.pi + 0.45)]
    imgs = [render_plane(T, tex) for T in Ts]
    X = np.array([0.52, 0.03, 0.0])
    uv0 = project(projection_matrix(K, Ts[0]), X[None])[0]
    fit = refine_on_ray(K, Ts[0], imgs[0], uv0, list(zip(imgs[1:], Ts[1:])), X + [0.0, 0.0, 0.015])
    assert fit is not None and fit.ncc > 0.9 and np.linalg.norm(fit.point - X) < 5e-4
    assert (fit.per_view > 0.9).all()
    # an occluding blank view does not pull the fit away: the best views decide
    fit2 = refine_on_ray(K, Ts[0], imgs[0], uv0, list(zip(imgs[1:], Ts[1:])) + [(np.zeros_like(imgs[0]), Ts[1])],
                         X + [0.0, 0.0, 0.015], keep_frac=0.5)
    assert np.linalg.norm(fit2.point - X) < 5e-4 and fit2.per_view[-1] < 0.5


def test_a_flat_patch_gives_no_fit():
    T = look_at(np.array([0.1, 0.0, 0.4]), np.array([0.5, 0.0, 0.0]))
    flat = np.full((480, 640), 100.0, np.float32)
    assert refine_on_ray(K, T, flat, (320.0, 240.0), [(flat, T)], np.array([0.5, 0.0, 0.0])) is None


def test_a_repeated_texture_shows_a_rival_depth_a_random_one_does_not():
    """Stripes across the views' baseline match again one period along the ray: the fit names that rival depth."""
    centre = np.array([0.5, 0.0, 0.0])
    Ts = [look_at(centre + 0.45 * np.array([np.cos(a) * np.cos(0.9), np.sin(a) * np.cos(0.9), np.sin(0.9)]), centre)
          for a in (np.pi, np.pi - 0.45, np.pi + 0.45)]
    X = np.array([0.52, 0.03, 0.0])
    uv0 = project(projection_matrix(K, Ts[0]), X[None])[0]
    rng = np.random.default_rng(0)
    random = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0)
    stripes = np.tile((127 + 100 * np.sin(np.arange(600) * 2 * np.pi / 12.0)).astype(np.float32)[:, None], (1, 600))
    fits = {}
    for name, tex in (("random", random), ("stripes", stripes)):
        imgs = [render_plane(T, tex) for T in Ts]
        fits[name] = refine_on_ray(K, Ts[0], imgs[0], uv0, list(zip(imgs[1:], Ts[1:])), X + [0.0, 0.0, 0.01])
    assert fits["random"].ncc - fits["random"].rival_ncc > 0.2
    f = fits["stripes"]
    assert f.ncc - f.rival_ncc < 0.05 and abs(f.rival_depth_m - f.depth_m) > 0.005


def test_point_view_ncc_says_which_views_show_a_known_point():
    from robot.geometry.ray_refine import point_view_ncc

    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0)
    other = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0)
    centre = np.array([0.5, 0.0, 0.0])
    Ts = [look_at(centre + 0.45 * np.array([np.cos(a) * np.cos(0.9), np.sin(a) * np.cos(0.9), np.sin(0.9)]), centre)
          for a in (np.pi, np.pi - 0.6, np.pi + 2.5)]
    X = np.array([0.51, -0.02, 0.0])
    uv0 = project(projection_matrix(K, Ts[0]), X[None])[0]
    # view 1 sees the same plane from 34 deg away; view 2 shows another texture there (the point hidden)
    ncc = point_view_ncc(K, Ts[0], render_plane(Ts[0], tex), uv0,
                         [(render_plane(Ts[1], tex), Ts[1]), (render_plane(Ts[2], other), Ts[2])], X, radius=6)
    assert ncc.shape == (2,) and ncc[0] > 0.9 and ncc[1] < 0.5
    assert point_view_ncc(K, Ts[0], render_plane(Ts[0], tex), uv0, [], X).shape == (0,)


def test_peak_width_is_the_run_within_the_drop_of_the_best():
    from robot.geometry.ray_refine import peak_width

    depths = np.arange(8) * 0.001
    prof = np.array([0.0, 0.5, 0.9, 0.96, 1.0, 0.99, 0.97, 0.5])
    assert abs(peak_width(depths, prof, 4, 0.05) - 0.003) < 1e-12  # samples 3..6
    assert peak_width(depths, prof, 4, 0.005) == 0.0
    assert abs(peak_width(depths, np.r_[prof[:4], np.inf * -1, prof[5:]], 3, 0.1) - 0.001) < 1e-12  # a gap ends it


def test_a_texture_along_the_epipolar_lines_gives_a_wide_peak_a_random_one_a_sharp_one():
    """Cameras side by side along y: their epipolar lines meet the plane along its y. A texture that varies only
    along x cannot fix the depth (the patch slides along itself): the fit's peak is wide; random texture: sharp."""
    centre = np.array([0.5, 0.0, 0.0])
    Ts = [look_at(np.array([0.2, y, 0.35]), centre) for y in (0.0, 0.1, -0.1)]
    X = np.array([0.52, 0.03, 0.0])
    uv0 = project(projection_matrix(K, Ts[0]), X[None])[0]
    rng = np.random.default_rng(2)
    random = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0)
    row = cv2.GaussianBlur(rng.uniform(0, 255, (1, 600)).astype(np.float32), (0, 0), 2.0)
    along_y = np.tile(row, (600, 1))  # texture columns run along the plane's x: constant along y
    widths = {}
    for name, tex in (("random", random), ("along_y", along_y)):
        imgs = [render_plane(T, tex) for T in Ts]
        fit = refine_on_ray(K, Ts[0], imgs[0], uv0, list(zip(imgs[1:], Ts[1:])), X + [0.0, 0.0, 0.01], radius=6)
        widths[name] = fit.peak_width_m
    assert widths["random"] < 0.003 and widths["along_y"] >= 0.006, widths


def _quad(T, tex, x0, x1, y0, y1, z):
    """A textured axis-aligned rectangle at height z seen by a camera at T: (float grey image, coverage mask)."""
    h, w = tex.shape
    c = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    uv = project(projection_matrix(K, T), c).astype(np.float32)
    H = cv2.getPerspectiveTransform(np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]), uv)
    return (cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR),
            cv2.warpPerspective(np.ones_like(tex), H, (640, 480), flags=cv2.INTER_LINEAR))


def test_a_patch_across_a_step_fits_the_strong_side_and_its_smaller_patch_the_centre():
    """A click on a faintly textured table 12 mm past the edge of a strongly textured block 10 mm high: the 13 px
    patch's block part dominates its NCC and pulls the fit onto the block's top plane; the 7 px patch around the
    click lies on the table and fits there, one plane step (10 mm / sin(elevation)) along the ray. On plain random
    texture both patch sizes agree."""
    centre = np.array([0.5, 0.0, 0.0])
    elev = 0.9
    Ts = [look_at(centre + 0.45 * np.array([np.cos(a) * np.cos(elev), np.sin(a) * np.cos(elev), np.sin(elev)]), centre)
          for a in (np.pi, np.pi - 0.45, np.pi + 0.45, np.pi - 0.25)]
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)).astype(np.float32), (0, 0), 2.0) - 127
    block = 127 + 3 * (cv2.GaussianBlur(rng.uniform(0, 255, (300, 300)).astype(np.float32), (0, 0), 2.0) - 127)
    X = np.array([0.5, 0.0, 0.0])
    uv0 = project(projection_matrix(K, Ts[0]), X[None])[0]
    fits = {}
    for name, gain, top in (("step", 0.08, True), ("plain", 1.0, False)):
        imgs = []
        for T in Ts:
            img, _ = _quad(T, (127 + gain * noise).astype(np.float32), 0.35, 0.65, -0.15, 0.15, 0.0)
            if top:
                up, m = _quad(T, block.astype(np.float32), 0.40, 0.488, -0.05, 0.05, 0.01)
                img = np.where(m > 0.5, up, img).astype(np.float32)
            imgs.append(img)
        fits[name] = refine_on_ray(K, Ts[0], imgs[0], uv0, list(zip(imgs[1:], Ts[1:])), X + [0.0, 0.0, 0.005],
                                   radius=6)
    f = fits["step"]
    assert f.point[2] > 0.008  # on the block's plane, 12 mm along the ray from the clicked table point
    assert f.small_ncc > 0.9 and abs(f.small_shift_m - f.point[2] / np.sin(elev)) < 0.0015  # the table, from there
    p = fits["plain"]
    assert np.linalg.norm(p.point - X) < 5e-4 and p.small_shift_m < 0.001
