"""The torch networks: shapes, the correlation layer, the losses, one training step."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")
import torch  # noqa: E402
from torch.nn import functional as F  # noqa: E402

from ispa_pose.geometry import AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS  # noqa: E402
from ispa_train import networks as N  # noqa: E402

B = 2
G = N.GRID
D = N.DESCRIPTOR_DIM


def unit_descriptors(seed: int, n: int = B) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, D, G, G, generator=g), dim=1)


# -- shapes -----------------------------------------------------------------------------


def test_trunk_is_stride_16_with_112_channels() -> None:
    trunk = N.Trunk(pretrained=False).eval()
    with torch.no_grad():
        y = trunk(torch.zeros(B, 3, 64, 64))
    assert y.shape == (B, N.TRUNK_CHANNELS, 4, 4)


def test_pretrained_trunk_loads_weights_and_gives_finite_features() -> None:
    torch.manual_seed(0)
    fresh = N.Trunk(pretrained=False)
    trunk = N.Trunk(pretrained=True).eval()
    # The ImageNet weights replaced the random initialization.
    w, w0 = trunk.stem[0].weight, fresh.stem[0].weight
    assert not torch.equal(w, w0)
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        y = trunk(x)
    assert y.shape == (1, N.TRUNK_CHANNELS, 4, 4)
    assert torch.isfinite(y).all() and y.abs().max() > 0


def test_lite2_trunk_loads_its_own_imagenet_weights_with_120_channels() -> None:
    lite2 = N.Trunk(pretrained=True, name="lite2").eval()
    assert len(lite2.blocks) == N.TRUNKS["lite2"].blocks == 15
    # Its stem is Lite2's ImageNet one: not a random one, not Lite0's (both 32 wide).
    torch.manual_seed(0)
    assert not torch.equal(lite2.stem[0].weight, N.Trunk(False, name="lite2").stem[0].weight)
    assert not torch.equal(lite2.stem[0].weight, N.Trunk(pretrained=True).stem[0].weight)
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        y = lite2(x)
    assert y.shape == (1, 120, 4, 4)
    assert torch.isfinite(y).all() and y.abs().max() > 0
    with pytest.raises(ValueError, match="unknown trunk 'lite9'; one of lite0, lite2"):
        N.Trunk(pretrained=False, name="lite9")


def test_heads_for_the_lite2_trunk_take_120_channels() -> None:
    f = torch.randn(B, 120, G, G)
    assert N.DescriptorHead(120)(f).shape == (B, D, G, G)
    az, el = N.CoarseClassifier(channels=120)(f)
    assert az.shape == (B, N.COARSE_AZIMUTH_BINS)
    assert N.DirectClassifier(channels=120)(f)[0].shape == (B, N.DIRECT_AZIMUTH_BINS)
    with pytest.raises(RuntimeError):  # a Lite0-sized head cannot take them
        N.CoarseClassifier()(f)


def test_correspondence_net_on_a_network_input() -> None:
    net = N.CorrespondenceNet(N.Trunk(pretrained=False), N.DescriptorHead()).eval()
    with torch.no_grad():
        desc, feats = net(torch.randn(B, 3, 160, 160))
    assert desc.shape == (B, D, G, G)
    assert feats.shape == (B, N.TRUNK_CHANNELS, G, G)
    assert torch.allclose(desc.norm(dim=1), torch.ones(B, G, G), atol=1e-5)


def test_descriptor_head_gives_unit_descriptors() -> None:
    head = N.DescriptorHead()
    d = head(torch.randn(B, N.TRUNK_CHANNELS, G, G))
    assert d.shape == (B, D, G, G)
    assert torch.allclose(d.norm(dim=1), torch.ones(B, G, G), atol=1e-5)


def test_inception_keeps_the_grid() -> None:
    m = N.Inception(G * G, 128)
    assert m(torch.randn(B, G * G, G, G)).shape == (B, 128, G, G)


def test_disparity_net_shape() -> None:
    assert N.DisparityNet()(torch.randn(B, 2, 40, 40)).shape == (B, 32, G, G)


def test_pose_estimator_shapes() -> None:
    m = N.PoseEstimator(AZIMUTH_BINS.n, ELEVATION_BINS.n, TILT_BINS.n)
    az, el, tilt, aux, aligned = m(
        unit_descriptors(0), unit_descriptors(1), torch.rand(B, 1, G, G), torch.rand(B, 32, G, G)
    )
    assert aligned.shape == (B, 1)
    assert az.shape == (B, AZIMUTH_BINS.n)
    assert el.shape == (B, ELEVATION_BINS.n)
    assert tilt.shape == (B, TILT_BINS.n)
    assert aux.shape == (B, N.AUX_AZIMUTH_BINS)


def test_the_scorer_branch_has_its_own_weights_and_the_same_outputs() -> None:
    torch.manual_seed(0)
    m = N.PoseEstimator(AZIMUTH_BINS.n, ELEVATION_BINS.n, TILT_BINS.n, scorer_branch=True).eval()
    inputs = (
        unit_descriptors(0),
        unit_descriptors(1),
        torch.rand(B, 1, G, G),
        torch.rand(B, 32, G, G),
    )
    az, el, tilt, aux, aligned = m(*inputs)
    assert aligned.shape == (B, 1) and az.shape == (B, AZIMUTH_BINS.n)
    # The Δ heads' gradients do not reach the branch; the scorer's do.
    az.sum().backward()
    assert all(p.grad is None for p in m.aligned.parameters())
    m.zero_grad()
    m(*inputs)[4].sum().backward()
    assert all(p.grad is not None for p in m.aligned.parameters())
    assert all(p.grad is None for p in m.fc.parameters())


def test_heads_for_a_14x14_grid() -> None:
    g = 14
    d = [F.normalize(torch.randn(B, N.DESCRIPTOR_DIM, g, g), dim=1) for _ in range(2)]
    disp = N.DisparityNet()(torch.randn(B, 2, 56, 56))
    assert disp.shape == (B, 32, g, g)
    az, *_ = N.PoseEstimator(AZIMUTH_BINS.n, ELEVATION_BINS.n, TILT_BINS.n, grid=g)(
        d[0], d[1], torch.rand(B, 1, g, g), disp
    )
    assert az.shape == (B, AZIMUTH_BINS.n)
    f = torch.randn(B, N.TRUNK_CHANNELS, g, g)
    assert N.CoarseClassifier(g)(f)[0].shape == (B, N.COARSE_AZIMUTH_BINS)
    assert N.DirectClassifier(g)(f)[0].shape == (B, N.DIRECT_AZIMUTH_BINS)
    with pytest.raises(RuntimeError):  # a 10x10 head cannot take 14x14 maps
        N.CoarseClassifier()(f)


def test_coarse_and_direct_classifier_shapes() -> None:
    f = torch.randn(B, N.TRUNK_CHANNELS, G, G)
    az, el = N.CoarseClassifier()(f)
    assert az.shape == (B, N.COARSE_AZIMUTH_BINS)
    assert el.shape == (B, len(N.COARSE_ELEVATION_EDGES) - 1)
    xa, xe, xt = N.DirectClassifier()(f)
    assert xa.shape == (B, N.DIRECT_AZIMUTH_BINS)
    assert xe.shape == (B, N.DIRECT_ELEVATION_BINS)
    assert xt.shape == (B, N.DIRECT_TILT_BINS)


# -- correlation --------------------------------------------------------------------------


def test_correlation_shape_sign_and_normalization() -> None:
    fa, fb = unit_descriptors(0), unit_descriptors(1)
    s = N.correlation(fa, fb)
    assert s.shape == (B, G * G, G, G)
    assert (s >= 0).all()
    norms = s.norm(dim=1)
    # Random unit vectors in 64-d: every location has some positive correlation.
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5)


def test_correlation_location_without_positive_match_is_all_zero() -> None:
    v = torch.nn.functional.normalize(torch.randn(D), dim=0)
    fa = v[None, :, None, None].expand(1, D, G, G).contiguous()
    fb = fa.clone()
    fb[0, :, 3, 4] = -v  # anti-parallel to every descriptor of F_a
    s = N.correlation(fa, fb)
    norms = s.norm(dim=1)[0]
    assert norms[3, 4] == 0
    keep = torch.ones(G, G, dtype=torch.bool)
    keep[3, 4] = False
    assert torch.allclose(norms[keep], torch.ones(G * G - 1), atol=1e-5)


def test_identical_maps_put_each_locations_peak_on_itself() -> None:
    f = unit_descriptors(2)
    s = N.correlation(f, f)
    # At I_b's location l = (i, j), the strongest channel is F_a's location k = l.
    peak = s.argmax(dim=1)  # (N, h, w)
    expected = torch.arange(G * G).reshape(G, G).expand(B, G, G)
    assert torch.equal(peak, expected)


# -- losses -------------------------------------------------------------------------------


def _nocs_and_masks() -> tuple[torch.Tensor, torch.Tensor]:
    """Surface points 0.1 apart on a plane: only a location and itself are within 0.08."""
    i, j = torch.meshgrid(torch.arange(G), torch.arange(G), indexing="ij")
    plane = torch.stack([0.1 * i - 0.45, 0.1 * j - 0.45, torch.zeros(G, G)])
    return plane.expand(B, 3, G, G).contiguous(), torch.ones(B, 1, G, G)


def test_contrastive_loss_prefers_matched_descriptors() -> None:
    fa = unit_descriptors(3)
    nocs, mask = _nocs_and_masks()
    matched = N.contrastive_loss(fa, fa.clone(), nocs, nocs, mask, mask)
    perm = torch.randperm(G * G, generator=torch.Generator().manual_seed(5))
    shuffled = fa.reshape(B, D, -1)[:, :, perm].reshape(B, D, G, G)
    mismatched = N.contrastive_loss(fa, shuffled, nocs, nocs, mask, mask)
    assert matched < 1e-3
    assert mismatched > 1.0


def test_contrastive_loss_without_positives_is_finite_with_finite_gradients() -> None:
    fa = unit_descriptors(6).requires_grad_(True)
    fb = unit_descriptors(7)
    nocs_a = torch.zeros(B, 3, G, G)
    nocs_b = torch.full((B, 3, G, G), 0.5)  # every pair ~0.87 apart: no positive
    mask = torch.ones(B, 1, G, G)
    loss = N.contrastive_loss(fa, fb, nocs_a, nocs_b, mask, mask)
    assert torch.isfinite(loss)
    loss.backward()
    assert fa.grad is not None and torch.isfinite(fa.grad).all()
    # Nothing on the object at all: zero, not NaN.
    empty = torch.zeros(B, 1, G, G)
    assert N.contrastive_loss(fa, fb, nocs_a, nocs_a, empty, empty) == 0


def test_contrastive_loss_ignores_background_locations() -> None:
    fa, fb = unit_descriptors(8), unit_descriptors(9)
    nocs, mask = _nocs_and_masks()
    off = mask.clone()
    off[:, :, :5] = 0
    base = N.contrastive_loss(fa, fb, nocs, nocs, off, off)
    fb2 = fb.clone()
    fb2[:, :, :5] = unit_descriptors(11)[:, :, :5]  # change only background descriptors
    assert torch.allclose(base, N.contrastive_loss(fa, fb2, nocs, nocs, off, off))


def test_soft_cross_entropy_is_minimal_at_the_target() -> None:
    g = torch.Generator().manual_seed(12)
    target = torch.softmax(torch.randn(4, 20, generator=g), dim=1)
    best = target.log().requires_grad_(True)
    loss = N.soft_cross_entropy(best, target)
    loss.backward()
    assert best.grad is not None and best.grad.abs().max() < 1e-6
    for _ in range(5):
        other = best.detach() + 0.3 * torch.randn(4, 20, generator=g)
        assert N.soft_cross_entropy(other, target) > loss
    # With one-hot targets it is the ordinary cross-entropy.
    hard = torch.eye(20)[:4]
    logits = torch.randn(4, 20, generator=g)
    ce = torch.nn.functional.cross_entropy(logits, torch.arange(4))
    assert torch.allclose(N.soft_cross_entropy(logits, hard), ce)


# -- training -----------------------------------------------------------------------------


def _one_step(seed: int) -> tuple[float, float, list[torch.Tensor]]:
    torch.manual_seed(seed)
    head, disp = N.DescriptorHead(), N.DisparityNet()
    pose = N.PoseEstimator(AZIMUTH_BINS.n, ELEVATION_BINS.n, TILT_BINS.n)
    mods = torch.nn.ModuleList([head, disp, pose]).eval()  # no dropout: a deterministic loss
    g = torch.Generator().manual_seed(100)
    fa = torch.randn(4, N.TRUNK_CHANNELS, G, G, generator=g)
    fb = torch.randn(4, N.TRUNK_CHANNELS, G, G, generator=g)
    alpha = torch.ones(4, 1, G, G)
    disparity = 0.05 * torch.randn(4, 2, 40, 40, generator=g)
    t_az = torch.from_numpy(AZIMUTH_BINS.soft_labels([-30.0, -3.0, 2.0, 45.0]))
    t_el = torch.from_numpy(ELEVATION_BINS.soft_labels([-5.0, 0.0, 3.0, 10.0]))

    def loss() -> torch.Tensor:
        az, el, _, _, _ = pose(head(fa), head(fb), alpha, disp(disparity))
        return N.soft_cross_entropy(az, t_az) + 0.5 * N.soft_cross_entropy(el, t_el)

    opt = torch.optim.SGD(mods.parameters(), lr=0.05)
    before = loss()
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = loss()
    return before.item(), after.item(), [p.detach().clone() for p in mods.parameters()]


def test_one_optimisation_step_decreases_the_loss_deterministically() -> None:
    b1, a1, w1 = _one_step(0)
    assert a1 < b1
    b2, a2, w2 = _one_step(0)
    assert (b1, a1) == (b2, a2)
    assert all(torch.equal(x, y) for x, y in zip(w1, w2, strict=True))


def test_the_trunk_splits_below_its_tuned_block_and_takes_a_tuned_one() -> None:
    torch.manual_seed(0)
    x = torch.randn(B, 3, 64, 64)
    full = N.Trunk(pretrained=True).eval()
    below = N.Trunk(pretrained=True, blocks=N.TRUNK_BLOCKS - N.TUNED_BLOCKS).eval()
    top = N.trunk_top().eval()
    with torch.no_grad():
        want = full(x)
        lower = below(x)
        assert lower.shape[1] == N.TRUNK_CHANNELS and lower.shape[2:] == want.shape[2:]
        assert torch.allclose(top(lower), want, atol=1e-5)  # pretrained top = the frozen trunk
        for p in top.parameters():
            p.add_(0.05 * torch.randn_like(p))
        tuned = N.Trunk(pretrained=True, top=top).eval()
        got = tuned(x)
    assert len(tuned.blocks) == N.TRUNK_BLOCKS
    assert torch.allclose(got, top(lower), atol=1e-5)  # the trunk runs the given block
    assert (got - want).abs().max() > 1e-2
