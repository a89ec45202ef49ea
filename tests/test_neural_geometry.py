"""The torch projection chain and samplers of hndr_neural agree with the shared numpy
ones (one source of truth for camera conventions)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scipy import ndimage  # noqa: E402

from hndr_classic.bundle import load_bundle  # noqa: E402
from hndr_classic.geometry import projection as npproj  # noqa: E402
from hndr_classic.geometry.pose import invert_rigid, so3_exp  # noqa: E402
from hndr_classic.geometry.sampling import bilinear_sample as np_bilinear  # noqa: E402
from hndr_classic.geometry.sampling import sample_patches as np_patches  # noqa: E402
from hndr_neural import geometry as tg  # noqa: E402
from hndr_neural.data import build_frame_data  # noqa: E402
from hndr_neural.model import median_filter, positional_encoding  # noqa: E402
from hndr_neural.synthetic import make_planes_bundle  # noqa: E402

RNG = np.random.default_rng(0)
K = np.array([[393.5, 0.0, 180.7], [0.0, 392.9, 239.2], [0.0, 0.0, 1.0]])


def _pose():
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.004, -0.003, 0.002]))
    T[:3, 3] = [0.004, -0.002, 0.0005]
    return T


def t64(a):
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def test_unproject_transform_project_match_numpy():
    pix = RNG.uniform([0, 0], [359, 479], size=(500, 2))
    z = RNG.uniform(0.2, 0.6, size=500)
    T = _pose()
    pts_np = npproj.unproject(pix, z, K)
    pts_t = tg.unproject(t64(pix[:, 0]), t64(pix[:, 1]), t64(z), t64(K))
    np.testing.assert_allclose(pts_t.numpy(), pts_np, rtol=0, atol=1e-12)
    q_np = npproj.transform_points(T, pts_np)
    q_t = tg.transform_points(t64(T), pts_t)
    np.testing.assert_allclose(q_t.numpy(), q_np, atol=1e-12)
    uv_np = npproj.project(q_np, K)
    u_t, v_t = tg.project(q_t, t64(K))
    np.testing.assert_allclose(np.stack([u_t.numpy(), v_t.numpy()], -1), uv_np, atol=1e-9)
    ref_np, zq_np = npproj.reproject(pix, z, K, T, K)
    np.testing.assert_allclose(uv_np, ref_np, atol=1e-12)
    np.testing.assert_allclose(q_t[:, 2].numpy(), zq_np, atol=1e-12)
    rays = tg.ray_directions(t64(pix[:, 0]), t64(pix[:, 1]), t64(K))
    np.testing.assert_allclose(rays.numpy(), npproj.unproject_jacobian_depth(pix, K), atol=1e-12)


def test_bilinear_sample_matches_numpy_including_borders():
    img = RNG.integers(0, 256, size=(23, 17, 3), dtype=np.uint8)
    pix = np.concatenate([
        RNG.uniform([-2, -2], [18, 24], size=(400, 2)),
        np.array([[0, 0], [16, 22], [16, 0], [0, 22], [15.5, 21.99], [-0.01, 3], [16.01, 3]]),
    ])
    vals_np, valid_np = np_bilinear(img, pix)
    vals_t, valid_t = tg.bilinear_sample(torch.from_numpy(img.reshape(-1, 3)), (23, 17),
                                         t64(pix[:, 0]), t64(pix[:, 1]))
    np.testing.assert_array_equal(valid_t.numpy(), valid_np)
    np.testing.assert_allclose(vals_t.numpy()[valid_np], vals_np[valid_np], atol=1e-4)
    # single-channel float map (the confidence map)
    c = RNG.normal(size=(23, 17)).astype(np.float32)
    cv_np, _ = np_bilinear(c, pix)
    cv_t, _ = tg.bilinear_sample(torch.from_numpy(c.reshape(-1)).double(), (23, 17),
                                 t64(pix[:, 0]), t64(pix[:, 1]))
    np.testing.assert_allclose(cv_t.numpy()[valid_np], cv_np[valid_np], atol=1e-5)


@pytest.mark.parametrize("K_patch", [3, 11])
def test_window_patch_sampler_matches_numpy_patches(K_patch):
    img = RNG.integers(0, 256, size=(40, 30, 3), dtype=np.uint8)
    r = (K_patch - 1) // 2
    centres = np.concatenate([
        RNG.uniform([r, r], [29 - r, 39 - r], size=(200, 2)),
        np.array([[r, r], [29 - r, 39 - r], [29 - r, r], [r + 0.5, 39 - r]]),
        RNG.uniform([-3, -3], [33, 43], size=(50, 2)),     # some invalid
    ])
    ref, ref_valid = np_patches(img, centres, K_patch)
    flat = torch.from_numpy(img.reshape(-1, 3))
    out, valid = tg.sample_patches_window(flat, (40, 30), t64(centres[:, 0]),
                                          t64(centres[:, 1]), K_patch)
    np.testing.assert_array_equal(valid.numpy(), ref_valid.all(axis=1))
    v = valid.numpy()
    assert v.sum() > 150
    np.testing.assert_allclose(out.numpy()[v], ref[v], atol=1e-4)
    # and the generic per-sample version agrees too
    off = tg.patch_offset_tensor(K_patch, dtype=torch.float64)
    out2, valid2 = tg.sample_patches(flat, (40, 30), t64(centres[:, 0]), t64(centres[:, 1]), off)
    np.testing.assert_array_equal(valid2.numpy(), ref_valid)
    np.testing.assert_allclose(out2.numpy()[ref_valid], ref[ref_valid], atol=1e-4)


def test_patch_sampler_gradient_matches_finite_difference():
    img = torch.from_numpy(RNG.integers(0, 256, size=(30, 30, 3), dtype=np.uint8).reshape(-1, 3))
    u = torch.tensor([12.3, 15.7], dtype=torch.float64, requires_grad=True)
    v = torch.tensor([14.2, 9.6], dtype=torch.float64, requires_grad=True)
    w = torch.rand(2, 121, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def f(u, v):
        p, _ = tg.sample_patches_window(img, (30, 30), u, v, 11)
        return (p * w).sum()

    f(u, v).backward()
    eps = 1e-6
    with torch.no_grad():
        fd_u = (f(u + torch.tensor([eps, 0.0], dtype=torch.float64), v)
                - f(u - torch.tensor([eps, 0.0], dtype=torch.float64), v)) / (2 * eps)
    assert float(u.grad[0]) == pytest.approx(float(fd_u), rel=1e-6)


def test_bundle_chain_matches_numpy_reproject(tmp_path):
    """FrameData holds exactly the bundle's K and relative poses, and the torch
    query->reference mapping equals numpy's reproject with them."""
    path = tmp_path / "b.npz"
    make_planes_bundle(path, num_frames=4, image_shape=(48, 36), depth_shape=(32, 24), seed=2)
    b = load_bundle(path)
    data = build_frame_data(b, [1, 2, 3], dtype=torch.float64)
    for row, i in enumerate(data.frame_ids):
        np.testing.assert_array_equal(data.K[row].numpy(), b.K[i])
        np.testing.assert_allclose(data.T_qry_from_ref[row].numpy(), b.T_qry_from_ref(i), atol=0)
    pix = RNG.uniform([3, 3], [32, 44], size=(100, 2))
    z = RNG.uniform(0.3, 0.5, size=100)
    T_ref_from_qry = invert_rigid(b.T_qry_from_ref(2))
    uv_np, z_np = npproj.reproject(pix, z, b.K[2], T_ref_from_qry, b.K[0])
    pts = tg.unproject(t64(pix[:, 0]), t64(pix[:, 1]), t64(z), data.K[2])
    pr = tg.transform_points(data.T_ref_from_qry[2], pts)
    u, v = tg.project(pr, data.K[0])
    np.testing.assert_allclose(np.stack([u.numpy(), v.numpy()], -1), uv_np, atol=1e-9)
    np.testing.assert_allclose(pr[:, 2].numpy(), z_np, atol=1e-12)


def test_image_to_depth_grid_matches_depth_intrinsics(tmp_path):
    from hndr_classic.geometry.camera import depth_grid_intrinsics

    Kd = depth_grid_intrinsics(K, (480, 360), (256, 192))
    pix = RNG.uniform([0, 0], [359, 479], size=(50, 2))
    # the same ray in both grids
    ud, vd = tg.image_to_depth_grid(t64(pix[:, 0]), t64(pix[:, 1]), (480, 360), (256, 192))
    ray_img = npproj.unproject_jacobian_depth(pix, K)
    ray_dep = npproj.unproject_jacobian_depth(np.stack([ud.numpy(), vd.numpy()], -1), Kd)
    np.testing.assert_allclose(ray_img, ray_dep, atol=1e-12)


def test_median_filter_matches_scipy():
    x = RNG.normal(size=(37, 29)).astype(np.float32)
    for k in (3, 5, 11):
        out = median_filter(torch.from_numpy(x), k, rows_per_chunk=7).numpy()
        ref = ndimage.median_filter(x, size=k, mode="mirror")
        np.testing.assert_array_equal(out, ref)


def test_median_filter_numpy_and_torch_selections_agree():
    """A CPU map without a gradient takes the np.partition selection, one with a
    gradient the torch.median one (the GPU's path): same values, both paddings,
    ties included (a quantised map)."""
    x = np.round(RNG.normal(size=(41, 23)) * 3).astype(np.float32) / 3
    for k in (5, 11):
        for pad in ("zero", "reflect"):
            fast = median_filter(torch.from_numpy(x), k, rows_per_chunk=9, padding=pad)
            xt = torch.from_numpy(x).requires_grad_()
            slow = median_filter(xt, k, rows_per_chunk=9, padding=pad)
            assert slow.requires_grad and not fast.requires_grad   # the two paths ran
            np.testing.assert_array_equal(fast.numpy(), slow.detach().numpy())
    ref = ndimage.median_filter(x, size=11, mode="constant", cval=0.0)
    np.testing.assert_array_equal(median_filter(torch.from_numpy(x), 11, padding="zero").numpy(),
                                  ref)


def test_positional_encoding_layout():
    p = torch.tensor([[0.25, 0.5, 0.4]], dtype=torch.float64)
    e = positional_encoding(p, 6, True)
    assert e.shape == (1, 39)
    np.testing.assert_allclose(e[0, :3].numpy(), p[0].numpy())
    # frequency k, sin then cos, for each coordinate
    k = 2
    np.testing.assert_allclose(e[0, 3 + 6 * k : 3 + 6 * k + 3].numpy(),
                               np.sin(2**k * np.pi * p[0].numpy()), atol=1e-12)
    np.testing.assert_allclose(e[0, 6 + 6 * k : 6 + 6 * k + 3].numpy(),
                               np.cos(2**k * np.pi * p[0].numpy()), atol=1e-12)
    assert positional_encoding(p, 4, False).shape == (1, 24)


def test_window_interpolation_analytic_derivatives():
    """The hand-written backward of the window interpolation (used when the image
    carries no gradient) against finite differences (gradcheck) and against
    autograd through the plain lerps."""
    from hndr_neural.geometry import interpolate_window

    win = torch.as_tensor(RNG.random((6, 4, 4, 2)) * 255)
    fu = torch.as_tensor(RNG.random((6, 1, 1, 1))).requires_grad_()
    fv = torch.as_tensor(RNG.random((6, 1, 1, 1))).requires_grad_()
    assert torch.autograd.gradcheck(interpolate_window, (win, fu, fv), eps=1e-6, atol=1e-6)
    gout = torch.as_tensor(RNG.normal(size=(6, 3, 3, 2)))
    fast = torch.autograd.grad((interpolate_window(win, fu, fv) * gout).sum(), (fu, fv))
    win_g = win.clone().requires_grad_()             # a differentiable window: plain lerps
    plain = torch.autograd.grad((interpolate_window(win_g, fu, fv) * gout).sum(), (fu, fv))
    for a, b in zip(fast, plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-9)
    only_u = torch.autograd.grad((interpolate_window(win, fu, fv.detach()) * gout).sum(), fu)
    torch.testing.assert_close(only_u[0], fast[0], rtol=1e-12, atol=1e-9)


def test_weighted_patch_ssd_derivatives():
    """The photometric term's hand-written backward against finite differences,
    in both patches (the reference patch carries a gradient under pose refinement)."""
    from hndr_neural.train import weighted_patch_ssd

    a = torch.as_tensor(RNG.random((5, 9, 3))).requires_grad_()
    b = torch.as_tensor(RNG.random((5, 9, 3))).requires_grad_()
    w = torch.as_tensor(RNG.random(9))
    assert torch.autograd.gradcheck(weighted_patch_ssd, (a, b, w), eps=1e-6, atol=1e-6)
    d = (a - b).detach()
    np.testing.assert_allclose(weighted_patch_ssd(a, b, w).detach().numpy(),
                               ((d * d).sum(-1) @ w).numpy(), rtol=1e-12)
    with pytest.raises(ValueError, match="weights"):
        weighted_patch_ssd(a, b, w.clone().requires_grad_())
    # one set of weights per patch (adaptive support): the same backward, row-wise
    w2 = torch.as_tensor(RNG.random((5, 9)))
    assert torch.autograd.gradcheck(weighted_patch_ssd, (a, b, w2), eps=1e-6, atol=1e-6)
    np.testing.assert_allclose(weighted_patch_ssd(a, b, w2).detach().numpy(),
                               ((d * d).sum(-1) * w2).sum(-1).numpy(), rtol=1e-12)


def test_adaptive_support_weights_hand_computed():
    """Pixels unlike the patch centre lose weight by exp(-d / gamma), gamma the
    median colour difference unless given; rows sum to one."""
    from hndr_neural.train import adaptive_support_weights

    # two 3x3 patches (K*K = 9, centre index 4), RGB
    p = torch.zeros((2, 9, 3), dtype=torch.float64)
    p[0, :, :] = 100.0
    p[0, [0, 3, 6]] = 160.0           # patch 0: the left column across an edge (d = 60)
    p[1] = torch.arange(9, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0, 3.0])
    g = torch.full((9,), 1 / 9, dtype=torch.float64)
    w = adaptive_support_weights(p, g, colour_scale=30.0)
    d0 = torch.tensor([60, 0, 0, 60, 0, 0, 60, 0, 0], dtype=torch.float64)
    want0 = torch.exp(-d0 / 30.0) / torch.exp(-d0 / 30.0).sum()
    torch.testing.assert_close(w[0], want0, rtol=1e-12, atol=0)
    d1 = (torch.arange(9, dtype=torch.float64) - 4).abs() * 2.0   # mean of 1, 2, 3 x |k - 4|
    want1 = torch.exp(-d1 / 30.0) / torch.exp(-d1 / 30.0).sum()
    torch.testing.assert_close(w[1], want1, rtol=1e-12, atol=0)
    assert w[0, 0] < 0.025 < 0.15 < w[0, 4]   # e^-2 of the weight of a pixel like the centre
    # measured scale: the median of all 18 differences
    d_all = torch.cat([d0, d1])
    gamma = float(d_all.median())
    w_m = adaptive_support_weights(p, g)
    want_m = torch.exp(-d0 / gamma) / torch.exp(-d0 / gamma).sum()
    torch.testing.assert_close(w_m[0], want_m, rtol=1e-12, atol=0)
    torch.testing.assert_close(w_m.sum(-1), torch.ones(2, dtype=torch.float64))
    assert not w_m.requires_grad


def test_adaptive_support_matches_a_background_pixel_on_the_background():
    """Foreground fattening, and what adaptive support does to it: a background pixel
    2 px from a textured foreground that moves away from it (so the pixel stays
    visible). Its 11x11 Gaussian patch matches best at the foreground's disparity;
    with adaptive support, at its own."""
    from hndr_neural.geometry import patch_weight_tensor
    from hndr_neural.train import adaptive_support_weights, weighted_patch_ssd

    rng = np.random.default_rng(5)
    H, W, d_fg, d_bg, edge = 40, 80, -6, 2, 40     # columns < edge: foreground
    fg = rng.uniform(0, 255, (H, W + 20, 3))       # strong texture
    bg = 120 + rng.uniform(-6, 6, (H, W + 20, 3))  # weak texture
    cols = np.arange(W)
    ref = np.where((cols < edge)[None, :, None], fg[:, 10:10 + W], bg[:, 10:10 + W])
    # reference pixel c is seen at c + d in the query (the foreground in front)
    qry = np.where((cols < edge + d_fg)[None, :, None], fg[:, 10 - d_fg:10 - d_fg + W],
                   bg[:, 10 - d_bg:10 - d_bg + W])
    K, r = 11, 5
    y, x = 20, edge + 2                            # background, 2 px from the edge

    def patch(img, xc):
        return torch.as_tensor(img[y - r:y + r + 1, xc - r:xc + r + 1].reshape(1, K * K, 3))

    g = patch_weight_tensor(K, dtype=torch.float64)           # sigma K / 5
    p_ref = patch(ref, x)
    shifts = list(range(-8, 9))

    def best(weights):
        costs = [float(weighted_patch_ssd(patch(qry, x + s), p_ref, weights)) for s in shifts]
        return shifts[int(np.argmin(costs))]

    assert best(g) == d_fg                                  # fattened
    assert best(adaptive_support_weights(p_ref, g)) == d_bg  # on its own surface


def test_shiftable_window_masks_hand_computed():
    """Whole patch, then left / right / upper / lower halves, each keeping the centre
    row or column (3x3: index 4 the centre)."""
    from hndr_neural.train import shiftable_window_masks

    m = shiftable_window_masks(3)
    want = torch.tensor([[1, 1, 1, 1, 1, 1, 1, 1, 1],
                         [1, 1, 0, 1, 1, 0, 1, 1, 0],
                         [0, 1, 1, 0, 1, 1, 0, 1, 1],
                         [1, 1, 1, 1, 1, 1, 0, 0, 0],
                         [0, 0, 0, 1, 1, 1, 1, 1, 1]], dtype=torch.float64)
    torch.testing.assert_close(m, want, rtol=0, atol=0)
    assert bool((shiftable_window_masks(11)[:, 60] == 1).all())   # the centre, always


def test_shiftable_window_weights_pick_the_cheapest_window():
    """The chosen window is the one whose renormalised weighted cost is lowest; its
    weights are the input weights masked and renormalised, per sample."""
    from hndr_neural.train import shiftable_window_masks, shiftable_window_weights

    a = torch.zeros((3, 9, 3), dtype=torch.float64)
    b = torch.zeros((3, 9, 3), dtype=torch.float64)
    b[0, [2, 5, 8]] = 10.0     # right column differs: the left half is exact
    b[1, [0, 1, 2]] = 10.0     # top row differs: the lower half is exact
    b[2] = 1.0                 # uniform difference: every window costs the same
    g = torch.tensor([1, 2, 1, 2, 4, 2, 1, 2, 1], dtype=torch.float64) / 16
    w = shiftable_window_weights(a, b, g, shiftable_window_masks(3))
    m = shiftable_window_masks(3)
    for i, k in ((0, 1), (1, 4), (2, 0)):   # ties: argmin takes the first, the whole patch
        want = g * m[k] / (g * m[k]).sum()
        torch.testing.assert_close(w[i], want, rtol=1e-12, atol=0)
    torch.testing.assert_close(w.sum(-1), torch.ones(3, dtype=torch.float64))
    # per-sample input weights are masked row by row
    g2 = torch.stack([g, torch.full((9,), 1 / 9, dtype=torch.float64), g])
    w2 = shiftable_window_weights(a, b, g2, m)
    torch.testing.assert_close(w2[1], m[4] / 6, rtol=1e-12, atol=0)


def test_shiftable_window_weights_match_a_window_by_window_loop():
    """Random patches and per-patch weights: the same choice and weights as the cost
    of each window computed on its own."""
    from hndr_neural.train import shiftable_window_masks, shiftable_window_weights

    gen = torch.Generator().manual_seed(3)
    a = torch.rand((200, 25, 3), generator=gen, dtype=torch.float64) * 255
    b = torch.rand((200, 25, 3), generator=gen, dtype=torch.float64) * 255
    w0 = torch.rand((200, 25), generator=gen, dtype=torch.float64)
    w0 = w0 / w0.sum(-1, keepdim=True)
    masks = shiftable_window_masks(5)
    got = shiftable_window_weights(a, b, w0, masks)
    e = ((a - b) ** 2).sum(-1)
    for i in range(200):
        cands = [w0[i] * mk / (w0[i] * mk).sum() for mk in masks]
        costs = torch.stack([(c * e[i]).sum() for c in cands])
        torch.testing.assert_close(got[i], cands[int(costs.argmin())], rtol=1e-12, atol=0)


def test_shiftable_windows_match_a_background_pixel_where_colour_cannot_tell():
    """Foreground fattening on the background pixel right at the edge, whose colours
    overlap the foreground's (adaptive support stays fattened there): the half
    window on the background's side matches at its own disparity."""
    from hndr_neural.geometry import patch_weight_tensor
    from hndr_neural.train import (adaptive_support_weights, shiftable_window_masks,
                                   shiftable_window_weights, weighted_patch_ssd)

    rng = np.random.default_rng(5)
    H, W, d_fg, d_bg, edge = 40, 80, -6, 2, 40
    fg = rng.uniform(0, 255, (H, W + 20, 3))
    bg = 128 + rng.uniform(-40, 40, (H, W + 20, 3))  # weaker, overlapping colours
    cols = np.arange(W)
    ref = np.where((cols < edge)[None, :, None], fg[:, 10:10 + W], bg[:, 10:10 + W])
    qry = np.where((cols < edge + d_fg)[None, :, None], fg[:, 10 - d_fg:10 - d_fg + W],
                   bg[:, 10 - d_bg:10 - d_bg + W])
    K, r = 11, 5
    y, x = 20, edge                                  # the first background column

    def patch(img, xc):
        return torch.as_tensor(img[y - r:y + r + 1, xc - r:xc + r + 1].reshape(1, K * K, 3))

    g = patch_weight_tensor(K, dtype=torch.float64)
    p_ref = patch(ref, x)
    masks = shiftable_window_masks(K)
    shifts = list(range(-8, 9))

    def best(weights_of):
        costs = []
        for s in shifts:
            p_q = patch(qry, x + s)
            costs.append(float(weighted_patch_ssd(p_q, p_ref, weights_of(p_q))))
        return shifts[int(np.argmin(costs))]

    assert best(lambda p_q: g) == d_fg                                    # fattened
    assert best(lambda p_q: adaptive_support_weights(p_ref, g)) == d_fg   # still
    assert best(lambda p_q: shiftable_window_weights(p_q, p_ref, g, masks)) == d_bg


def test_alpha_map_floor_scaled_by_the_blur_variance():
    """``floor = "blur_scaled"``: the paper's alpha is scaled by sigma_L^2 /
    (sigma_L^2 + v_b) like the measured weight, so it holds on smooth surfaces and
    vanishes at a depth edge; ``"alpha"`` keeps it everywhere."""
    from hndr_neural.lidar_likelihood import LidarLikelihood, alpha_map

    sl = 1e-3
    lik = LidarLikelihood(sigma_e2=1e-4, sigma_l_m=sl, rho=0.1, q_eff=10.0, footprint_px=50.0,
                          blur_px=2.0, alpha_flat=0.2, pixels=1000)
    kappa = 1e-4 / (10.0 * 50.0)                    # 2e-7: measured weight 0.2 at v_b = 0
    v = np.array([[0.0, sl ** 2, 1e4 * sl ** 2]])
    for alpha in (0.01, 1.0):
        want_alpha = np.maximum(kappa / (sl ** 2 + v), alpha)
        np.testing.assert_allclose(alpha_map(lik, v, alpha), want_alpha, rtol=1e-12)
        want_scaled = np.maximum(kappa / (sl ** 2 + v), alpha * sl ** 2 / (sl ** 2 + v))
        np.testing.assert_allclose(alpha_map(lik, v, alpha, "blur_scaled"), want_scaled,
                                   rtol=1e-12)
    got = alpha_map(lik, v, 1.0, "blur_scaled")
    assert got[0, 0] == 1.0 and got[0, 1] == 0.5 and got[0, 2] < 1e-3
    with pytest.raises(ValueError, match="floor"):
        alpha_map(lik, v, 0.01, "none")
