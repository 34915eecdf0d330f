"""Mamba blocks against expectations built here from the reference scan, independently of the model code."""
import torch
import torch.nn.functional as F

from mambatrack_ros.model.mamba import BiMambaMixer, MambaMixer, RMSNorm, ssm_scan
from mambatrack_ros.model.selective_scan import selective_scan_ref


def _one_direction(x, z, conv, x_proj, dt_proj, a_log, d_skip):
    """mamba_inner_ref for one direction: x, z (B, D, L) -> y (B, D, L)."""
    length = x.shape[-1]
    rank, n = dt_proj.in_features, a_log.shape[1]
    x = F.silu(conv(x)[..., :length])
    x_dbl = x_proj(x.transpose(1, 2))  # (B, L, R + 2N)
    delta = (x_dbl[..., :rank] @ dt_proj.weight.T).transpose(1, 2)
    b_mat = x_dbl[..., rank:rank + n].transpose(1, 2)
    c_mat = x_dbl[..., rank + n:].transpose(1, 2)
    return selective_scan_ref(x, delta, -torch.exp(a_log), b_mat, c_mat, d_skip, z,
                              delta_bias=dt_proj.bias, delta_softplus=True)


def test_bidirectional_mixer_is_forward_plus_flipped_backward_averaged():
    torch.manual_seed(0)
    mixer = BiMambaMixer(d_model=16, d_state=4, d_conv=4, expand=2).eval()
    with torch.no_grad():  # make the two branches really differ
        mixer.A_b_log.add_(0.3)
        mixer.D_b.mul_(-0.5)
    h = torch.randn(2, 11, 16)
    with torch.no_grad():
        x, z = (mixer.in_proj(h).transpose(1, 2)).chunk(2, dim=1)
        y_f = _one_direction(x, z, mixer.conv1d, mixer.x_proj, mixer.dt_proj, mixer.A_log, mixer.D)
        y_b = _one_direction(x.flip(-1), z.flip(-1), mixer.conv1d_b, mixer.x_proj_b, mixer.dt_proj_b,
                             mixer.A_b_log, mixer.D_b).flip(-1)
        expected = mixer.out_proj(((y_f + y_b) / 2).transpose(1, 2))
        got = mixer(h)
    assert got.shape == (2, 11, 16)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


def test_stacked_weights_follow_in_place_updates_and_loads():
    """Without a gradient the branches' stacked weights are cached; changing, loading or training them must
    restack (the cache is keyed on every weight's storage and version).
    """
    torch.manual_seed(5)
    mixer = BiMambaMixer(d_model=16, d_state=4).eval()
    h = torch.randn(1, 9, 16)
    with torch.no_grad():
        first = mixer(h)
        assert torch.equal(mixer(h), first)
        mixer.conv1d_b.weight.mul_(-1.0)
        changed = mixer(h)
    assert not torch.allclose(changed, first)
    other = BiMambaMixer(d_model=16, d_state=4).eval()
    other.load_state_dict(mixer.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(other(h), changed)
        mixer.load_state_dict(BiMambaMixer(d_model=16, d_state=4).state_dict())
        assert not torch.allclose(mixer(h), changed)
    trained = mixer(h)  # with a gradient: stacked afresh, and the weights get gradients
    trained.sum().backward()
    assert mixer.conv1d_b.weight.grad is not None and mixer.x_proj_b.weight.grad is not None
    with torch.inference_mode():  # weights made there keep no version: stacked afresh, every call
        made_there = BiMambaMixer(d_model=16, d_state=4).eval()
        before = made_there(h)
        made_there.conv1d.weight.mul_(-1.0)
        assert not torch.allclose(made_there(h), before)


def test_causal_mixer_matches_reference_and_ignores_the_future():
    torch.manual_seed(1)
    mixer = MambaMixer(d_model=12, d_state=4).eval()
    h = torch.randn(1, 9, 12)
    with torch.no_grad():
        x, z = mixer.in_proj(h).transpose(1, 2).chunk(2, dim=1)
        expected = mixer.out_proj(
            _one_direction(x, z, mixer.conv1d, mixer.x_proj, mixer.dt_proj, mixer.A_log, mixer.D).transpose(1, 2))
        got = mixer(h)
        changed = h.clone()
        changed[:, 6:] = torch.randn(1, 3, 12)
        got_changed = mixer(changed)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(got_changed[:, :6], got[:, :6])
    assert not torch.allclose(got_changed[:, 6:], got[:, 6:])


def test_grouped_scan_equals_separate_scans():
    torch.manual_seed(2)
    batch, d, length, n, rank, k = 2, 6, 7, 3, 2, 3
    xs = torch.randn(batch, k * d, length)
    zs = torch.randn(batch, k * d, length)
    x_proj_w = torch.randn(k, rank + 2 * n, d) * 0.3
    dt_w = torch.randn(k, d, rank) * 0.3
    dt_b = torch.randn(k * d) * 0.1 - 2
    a_log = torch.rand(k * d, n)
    d_skip = torch.randn(k * d)
    together = ssm_scan(xs, k, x_proj_w, dt_w, dt_b, a_log, d_skip, zs)
    for i in range(k):
        sl = slice(i * d, (i + 1) * d)
        alone = ssm_scan(xs[:, sl], 1, x_proj_w[i:i + 1], dt_w[i:i + 1], dt_b[sl], a_log[sl], d_skip[sl], zs[:, sl])
        torch.testing.assert_close(together[:, sl], alone, atol=1e-5, rtol=1e-4)


def test_rmsnorm_formula_and_dtype():
    norm = RMSNorm(8)
    with torch.no_grad():
        norm.weight.copy_(torch.linspace(0.5, 2.0, 8))
    x = torch.randn(3, 8)
    expected = x / torch.sqrt((x ** 2).mean(-1, keepdim=True) + 1e-5) * norm.weight
    torch.testing.assert_close(norm(x), expected)
    assert norm(x.double()).dtype == torch.float64


def test_mixer_initialisation_follows_mamba():
    mixer = BiMambaMixer(d_model=32, d_state=16)
    a = -torch.exp(mixer.A_log)
    torch.testing.assert_close(a[0], -torch.arange(1, 17, dtype=torch.float32))
    dt = F.softplus(mixer.dt_proj_b.bias)
    assert dt.min() >= 1e-4 - 1e-7 and dt.max() <= 0.1 + 1e-6
    assert torch.equal(mixer.D_b, torch.ones(64))
    assert mixer.x_proj.weight.shape == (2 + 32, 64)  # dt_rank ceil(32 / 16) = 2, plus B and C


def test_ss2d_scans_rows_columns_and_their_reverses():
    from mambatrack_ros.model.mlle import SS2D

    torch.manual_seed(3)
    ss2d = SS2D(dim=4, d_state=3, expand=1).eval()
    b, h, w = 1, 3, 5  # not square, so rows and columns cannot be confused
    x = torch.randn(b, 4, h, w)
    d = ss2d.d_inner
    with torch.no_grad():
        xz = torch.einsum("oc,bchw->bohw", ss2d.in_proj.weight, x)
        x_in, z = xz[:, :d], xz[:, d:]
        x_in = F.silu(ss2d.conv2d(x_in)).flatten(2)
        index = torch.arange(h * w).view(h, w)
        orders = [index.flatten(), index.T.flatten(), index.flatten().flip(0), index.T.flatten().flip(0)]
        total = torch.zeros(b, d, h * w)
        rank, n = ss2d.dt_projs_weight.shape[-1], ss2d.d_state
        for k, order in enumerate(orders):
            seq = x_in[:, :, order]
            x_dbl = torch.einsum("cd,bdl->bcl", ss2d.x_proj_weight[k], seq)
            delta = torch.einsum("dr,brl->bdl", ss2d.dt_projs_weight[k], x_dbl[:, :rank])
            sl = slice(k * d, (k + 1) * d)
            y = selective_scan_ref(seq, delta, -torch.exp(ss2d.A_logs[sl]), x_dbl[:, rank:rank + n],
                                   x_dbl[:, rank + n:], ss2d.Ds[sl], None, ss2d.dt_projs_bias[k], True)
            total[:, :, order] += y
        y = F.layer_norm(total.transpose(1, 2), (d,), ss2d.out_norm.weight, ss2d.out_norm.bias)
        y = y.transpose(1, 2).reshape(b, d, h, w) * F.silu(z)
        expected = torch.einsum("oc,bchw->bohw", ss2d.out_proj.weight, y)
        got = ss2d(x)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)
