"""Action head pieces: unicycle action space, action_in_proj, flow matching, history tokenizer."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from flashdrive_train.model.action_proj import FourierEncoder, PerWaypointActionInProj
from flashdrive_train.model.action_space import UnicycleAccelCurvatureActionSpace, yaw_to_rot
from flashdrive_train.model.config import (
    ActionInProjConfig,
    ActionSpaceConfig,
    DiffusionConfig,
    TokenConfig,
)
from flashdrive_train.model.flow_matching import FlowMatching
from flashdrive_train.model.history_tokenizer import DeltaTrajectoryTokenizer
from flashdrive_train.model.text import RMSNorm

DT = 0.1


# ---------------------------------------------------------------------------------------------
# action space


@functools.cache
def simulate_case(case: str):
    return simulate_unicycle(*CASES[case])


def simulate_unicycle(accel_fn, kappa_fn, v_start: float, n_hist: int = 16, n_fut: int = 64, sub: int = 100):
    """Ground-truth poses of a continuous unicycle (midpoint rule at dt/sub), in the t0 frame.

    Time runs from -(n_hist-1)·dt (speed v_start) to n_fut·dt; t0 is the last history pose.
    Returns hist_xyz (16, 3), hist_rot (16, 3, 3), fut_xyz (64, 3), fut_rot (64, 3, 3).
    """
    h = DT / sub
    t0 = -(n_hist - 1) * DT
    t, x, y, th, v = t0, 0.0, 0.0, 0.0, v_start
    poses = [(x, y, th)]
    for k in range((n_hist - 1 + n_fut) * sub):
        tm = t + 0.5 * h
        vm = v + 0.5 * h * accel_fn(t)
        thm = th + 0.5 * h * kappa_fn(t) * v
        x += h * vm * math.cos(thm)
        y += h * vm * math.sin(thm)
        th += h * kappa_fn(tm) * vm
        v += h * accel_fn(tm)
        t = t0 + (k + 1) * h
        if (k + 1) % sub == 0:
            poses.append((x, y, th))
    p = torch.tensor(poses, dtype=torch.float64)
    x0, y0, th0 = p[n_hist - 1]
    c, s = math.cos(th0), math.sin(th0)
    dx, dy = p[:, 0] - x0, p[:, 1] - y0
    xyz = torch.stack([c * dx + s * dy, -s * dx + c * dy, torch.zeros_like(dx)], dim=-1).float()
    rot = yaw_to_rot(p[:, 2] - th0).float()
    return xyz[:n_hist], rot[:n_hist], xyz[n_hist:], rot[n_hist:]


CASES = {
    # 8 m/s at -1.5 s, gentle acceleration on a 50 m radius arc
    "arc": (lambda t: 0.5, lambda t: 0.02, 8.0),
    # 15 m/s braking at -2 m/s^2, straight (still 2.2 m/s at 6.4 s)
    "braking": (lambda t: -2.0, lambda t: 0.0, 15.0),
    # 12 m/s lane change: curvature one sine period over the horizon, heading back to 0, 3.75 m left
    "lane_change": (lambda t: 0.0, lambda t: 0.004 * math.sin(2 * math.pi * t / 6.4), 12.0),
}


@pytest.fixture(scope="module")
def space() -> UnicycleAccelCurvatureActionSpace:
    return UnicycleAccelCurvatureActionSpace(ActionSpaceConfig())


@pytest.mark.parametrize("case", sorted(CASES))
def test_traj_action_traj_roundtrip(space, case):
    """traj -> action -> traj: measured max xy error 3.6 mm (arc), 3.2 mm (braking), 1.9 mm (lane
    change) over 6.4 s, mostly the ridge-biased v0 estimate (~6e-5 relative); tolerance 1 cm.
    Fitted controls vs the simulated ones: accel within 4e-3 m/s² (edges, 4e-4 inside), curvature
    within 2e-5 1/m."""
    accel_fn, kappa_fn, _ = CASES[case]
    hx, hr, fx, fr = simulate_case(case)
    action = space.traj_to_action(fx[None], fr[None], hx[None], hr[None])
    assert action.shape == (1, 64, 2) and action.dtype == torch.float32
    xyz, rot = space.action_to_traj(action, hx[None], hr[None])
    err = (xyz[0, :, :2] - fx[:, :2]).norm(dim=-1)
    assert err.max() < 0.01, f"{case}: max xy error {err.max():.4f} m"
    yaw_err = torch.atan2(rot[0, :, 1, 0], rot[0, :, 0, 0]) - torch.atan2(fr[:, 1, 0], fr[:, 0, 0])
    assert yaw_err.abs().max() < 1e-3
    # the fitted controls are the simulated ones (the smoothing is one-sided at the edges)
    accel, kappa = space.denormalize(action[0])
    t = torch.arange(64) * DT
    a_true = torch.tensor([accel_fn(float(s) + DT / 2) for s in t])
    k_true = torch.tensor([kappa_fn(float(s) + DT / 2) for s in t])
    assert (accel - a_true).abs().max() < 1e-2 and (accel - a_true)[2:-2].abs().max() < 2e-3
    assert (kappa - k_true).abs().max() < 5e-5


def test_roundtrip_batched_equals_single(space):
    items = [simulate_case(c) for c in sorted(CASES)]
    hx, hr, fx, fr = (torch.stack(parts) for parts in zip(*items, strict=True))
    batched = space.traj_to_action(fx, fr, hx, hr)
    for i, (h_xyz, h_rot, f_xyz, f_rot) in enumerate(items):
        single = space.traj_to_action(f_xyz[None], f_rot[None], h_xyz[None], h_rot[None])
        torch.testing.assert_close(batched[i : i + 1], single, rtol=1e-5, atol=1e-5)


def test_action_to_traj_constant_accel_closed_form(space):
    v, a, z = 10.0, 1.2, 0.3
    th = torch.arange(-15, 1) * DT
    hx = torch.stack([v * th, torch.zeros_like(th), torch.full_like(th, z)], dim=-1)[None]
    hr = yaw_to_rot(torch.zeros(1, 16))
    action = space.normalize(torch.full((1, 64), a), torch.zeros(1, 64))
    t = torch.arange(1, 65) * DT
    expected_x = v * t + 0.5 * a * t * t  # the trapezoid rule is exact for linear v

    xyz, rot = space.action_to_traj(action, hx, hr, v0=torch.tensor([v]))
    torch.testing.assert_close(xyz[0, :, 0], expected_x, rtol=0, atol=1e-4)
    assert xyz[0, :, 1].abs().max() == 0 and (xyz[0, :, 2] == z).all()
    torch.testing.assert_close(rot, torch.eye(3).expand(1, 64, 3, 3))

    # with v0 estimated from the history (regularised least squares: ridge bias ~6e-4 m/s)
    v0 = space.estimate_v0(hx, hr)
    assert abs(v0.item() - v) < 1e-3
    xyz, _ = space.action_to_traj(action, hx, hr)
    torch.testing.assert_close(xyz[0, :, 0], expected_x, rtol=0, atol=1e-2)


def test_normalisation_roundtrip_and_values(space):
    cfg = ActionSpaceConfig()
    accel = torch.tensor([[cfg.accel_mean, cfg.accel_mean + cfg.accel_std, -3.0]])
    kappa = torch.tensor([[cfg.curvature_mean, cfg.curvature_mean - cfg.curvature_std, 0.1]])
    norm = space.normalize(accel, kappa)
    torch.testing.assert_close(norm[0, :2], torch.tensor([[0.0, 0.0], [1.0, -1.0]]), atol=1e-6, rtol=0)
    a2, k2 = space.denormalize(norm)
    torch.testing.assert_close(a2, accel)
    torch.testing.assert_close(k2, kappa)


def test_bounds_clamp(space):
    # 0 -> 25 m/s in 1 s: ~25 m/s^2 at the start, far above the 9.8 bound
    v = torch.cat([torch.linspace(0, 25, 11), torch.full((54,), 25.0)])
    x = torch.cumsum(0.5 * DT * (v[:-1] + v[1:]), dim=0)
    fx = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)[None]
    fr = yaw_to_rot(torch.zeros(1, 64))
    hx, hr = torch.zeros(1, 16, 3), yaw_to_rot(torch.zeros(1, 16))
    raw = space.traj_to_action(fx, fr, hx, hr, clamp=False)
    clamped = space.traj_to_action(fx, fr, hx, hr)
    a_raw, _ = space.denormalize(raw)
    a_cl, k_cl = space.denormalize(clamped)
    assert a_raw.max() > 9.8 + 1.0
    torch.testing.assert_close(a_cl.max(), torch.tensor(9.8))
    assert a_cl.min() >= -9.8 - 1e-5 and k_cl.abs().max() <= 0.33 + 1e-6
    assert not space.is_within_bounds(raw).item() and space.is_within_bounds(clamped).item()


def test_action_space_buffers_persistent_and_rebuilt():
    cfg = ActionSpaceConfig()
    sp = UnicycleAccelCurvatureActionSpace(cfg)
    assert set(sp.state_dict()) == {"accel_mean", "accel_std", "curvature_mean", "curvature_std"}
    for name in sp.state_dict():
        getattr(sp, name).zero_()
    sp.reset_buffers()
    for name, value in sp.state_dict().items():
        assert value.item() == pytest.approx(getattr(cfg, name), rel=1e-6)
    # a 1.5-style checkpoint that omits them loads non-strictly and is then refilled
    fresh = UnicycleAccelCurvatureActionSpace(cfg)
    missing = fresh.load_state_dict({}, strict=False).missing_keys
    assert sorted(missing) == sorted(sp.state_dict())


# ---------------------------------------------------------------------------------------------
# flow matching


@pytest.mark.parametrize("steps", [1, 2, 3, 10])
def test_euler_exact_on_straight_line_flow(steps):
    """For one data point the flow is v(x_t, t) = (x − x_t)/(1 − t) = x − ε along the path, so
    Euler lands on the data for any step count (and t reaches velocity_fn with the right values)."""
    fm = FlowMatching(DiffusionConfig())
    g = torch.Generator().manual_seed(1)
    data = torch.randn(3, 64, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(3, 64, 2, generator=g, dtype=torch.float64)
    seen = []

    def velocity(x_t, t):
        assert t.shape == (3, 1, 1)
        seen.append(t[0, 0, 0].item())
        return (data - x_t) / (1 - t)

    out = fm.sample(velocity, data.shape, num_steps=steps, noise=noise)
    torch.testing.assert_close(out, data, rtol=0, atol=1e-6)
    assert seen == pytest.approx([i / steps for i in range(steps)], abs=1e-6)


def test_euler_reuse_schedule():
    fm = FlowMatching(DiffusionConfig(num_inference_steps=4))
    noise = torch.zeros(2, 5, 2)
    calls = []

    def velocity(x_t, t):  # v = t, so reuse is visible in the result
        calls.append(t[0, 0, 0].item())
        return t.expand_as(x_t).clone()

    out = fm.sample(velocity, noise.shape, noise=noise, reuse=[False, True, True, False])
    assert calls == pytest.approx([0.0, 0.75])
    # steps of 0.25: velocities 0, 0 (reused), 0 (reused), 0.75
    torch.testing.assert_close(out, torch.full_like(noise, 0.25 * 0.75))
    plain = fm.sample(velocity, noise.shape, noise=noise)
    torch.testing.assert_close(plain, torch.full_like(noise, 0.25 * (0 + 0.25 + 0.5 + 0.75)))
    with pytest.raises(ValueError):
        fm.sample(velocity, noise.shape, noise=noise, reuse=[True, False, False, False])


def test_interpolate_target_loss_golden():
    fm = FlowMatching(DiffusionConfig())
    x = torch.tensor([[[2.0, -1.0]], [[0.5, 4.0]]])
    eps = torch.tensor([[[-1.0, 3.0]], [[1.5, 0.0]]])
    t = torch.tensor([0.25, 1.0])
    torch.testing.assert_close(fm.interpolate(x, eps, t), torch.tensor([[[-0.25, 2.0]], [[0.5, 4.0]]]))
    torch.testing.assert_close(fm.interpolate(x, eps, t.view(2, 1, 1)), fm.interpolate(x, eps, t))
    torch.testing.assert_close(fm.target(x, eps), torch.tensor([[[3.0, -4.0]], [[-1.0, 4.0]]]))
    pred = torch.zeros_like(x)
    assert fm.loss(pred, fm.target(x, eps)).item() == pytest.approx((9 + 16 + 1 + 16) / 4)


def test_beta_t_sampler_range_and_mean():
    cfg = DiffusionConfig()
    fm = FlowMatching(cfg)
    n = 200_000
    t = fm.sample_t(n, generator=torch.Generator().manual_seed(0))
    assert t.shape == (n,) and t.dtype == torch.float32
    assert t.min() > 0 and t.max() <= cfg.t_max
    # t = t_max·(1 − B), B ~ Beta(a, b): E[t] = t_max·b/(a+b), sd = t_max·sqrt(ab/((a+b)²(a+b+1)))
    a, b = cfg.beta_alpha, cfg.beta_beta
    mean = cfg.t_max * b / (a + b)
    sd = cfg.t_max * math.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))
    assert abs(t.double().mean().item() - mean) < 5 * sd / math.sqrt(n)
    assert abs(t.double().std().item() - sd) < 0.01 * sd
    # reproducible from the generator, independent of the global RNG
    again = fm.sample_t(n, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(t, again, rtol=0, atol=0)


def test_uniform_t_sampler():
    fm = FlowMatching(DiffusionConfig(t_sampler="uniform"))
    t = fm.sample_t(100_000, generator=torch.Generator().manual_seed(0))
    assert t.min() > 0 and t.max() <= 0.999
    assert abs(t.mean().item() - 0.999 / 2) < 5 * 0.999 / math.sqrt(12 * 100_000)


# ---------------------------------------------------------------------------------------------
# action_in_proj


def test_fourier_features_golden():
    enc = FourierEncoder(4, max_freq=100.0)
    torch.testing.assert_close(enc.freqs, torch.tensor([[1.0, 100.0]]))
    r2 = math.sqrt(2.0)
    # f=1: sin(π/2), cos(π/2); f=100: sin(50π), cos(50π)
    torch.testing.assert_close(
        enc(torch.tensor([0.25])), torch.tensor([[r2, 0.0, 0.0, r2]]), rtol=0, atol=1e-5
    )
    enc20 = FourierEncoder(20, max_freq=100.0)
    assert enc20.freqs.shape == (1, 10)
    torch.testing.assert_close(enc20.freqs[0], torch.tensor([10 ** (2 * k / 9) for k in range(10)]))
    x = torch.tensor(0.013)
    f1 = 10 ** (2 / 9)
    out = enc20(x)
    assert out.shape == (20,)
    assert out[1].item() == pytest.approx(r2 * math.sin(2 * math.pi * f1 * 0.013), abs=1e-6)
    assert out[11].item() == pytest.approx(r2 * math.cos(2 * math.pi * f1 * 0.013), abs=1e-6)


def test_action_in_proj_names_exactly_alpamayo():
    proj = PerWaypointActionInProj(ActionInProjConfig(), out_dim=2048)
    expected = {
        "sinus.0.freqs",
        "sinus.1.freqs",
        "timestep_fourier_encoder.freqs",
        "encoder.trunk.0.weight",
        "encoder.trunk.0.bias",
        "encoder.trunk.2.weight",
        "encoder.trunk.3.weight",
        "encoder.trunk.3.bias",
        "encoder.trunk.5.weight",
        "encoder.trunk.6.weight",
        "encoder.trunk.6.bias",
        "norm.weight",
        "norm.bias",
    }
    state = proj.state_dict()
    assert set(state) == expected
    assert state["encoder.trunk.0.weight"].shape == (512, 60)
    assert state["encoder.trunk.6.weight"].shape == (2048, 512)
    assert state["sinus.0.freqs"].shape == (1, 10)
    # R1's action_in_proj is ~1.35M parameters
    assert sum(p.numel() for p in proj.parameters()) == pytest.approx(1.35e6, rel=0.01)
    # other depths keep the same period of 3: Linear, SiLU, RMSNorm, ..., Linear
    trunk = PerWaypointActionInProj(ActionInProjConfig(num_enc_layers=3), out_dim=32).encoder.trunk
    assert [i for i, m in enumerate(trunk) if isinstance(m, torch.nn.Linear)] == [0, 3, 6, 9]
    assert [i for i, m in enumerate(trunk) if isinstance(m, RMSNorm)] == [2, 5, 8]


def test_action_in_proj_forward_shapes_and_t_forms():
    proj = PerWaypointActionInProj(ActionInProjConfig(hidden_size=32, num_fourier_feats=8), out_dim=48)
    x = torch.randn(3, 16, 2)
    t = torch.tensor([0.1, 0.5, 0.9])
    out = proj(x, t)
    assert out.shape == (3, 16, 48)
    torch.testing.assert_close(proj(x, t.view(3, 1, 1)), out)
    torch.testing.assert_close(proj(x, t[:, None].expand(3, 16)), out)  # a time per waypoint
    torch.testing.assert_close(proj(x, 0.5)[1], out[1])
    # LayerNorm output: zero mean, unit variance per token
    torch.testing.assert_close(out.mean(-1), torch.zeros(3, 16), atol=1e-5, rtol=0)


def test_action_in_proj_buffers_rebuilt_from_config():
    cfg = ActionInProjConfig(hidden_size=32, num_fourier_feats=8)
    proj = PerWaypointActionInProj(cfg, out_dim=16)
    reference = {k: v.clone() for k, v in proj.state_dict().items()}
    x, t = torch.randn(2, 8, 2), torch.rand(2)
    expected = proj(x, t)
    # a 1.5-style checkpoint: weights only, no freqs
    weights = {k: v for k, v in reference.items() if not k.endswith("freqs")}
    fresh = PerWaypointActionInProj(cfg, out_dim=16)
    for buf in fresh.buffers():
        buf.zero_()
    missing = fresh.load_state_dict(weights, strict=False).missing_keys
    assert sorted(missing) == ["sinus.0.freqs", "sinus.1.freqs", "timestep_fourier_encoder.freqs"]
    fresh.reset_buffers()
    for name, buf in fresh.named_buffers():
        torch.testing.assert_close(buf, reference[name], rtol=0, atol=0)
    torch.testing.assert_close(fresh(x, t), expected)


# ---------------------------------------------------------------------------------------------
# history tokenizer


def test_history_tokenizer_golden_ids():
    tok = DeltaTrajectoryTokenizer((-1.0, -1.0, -2.0), (1.0, 1.0, 2.0), num_bins=11)
    hist = torch.tensor([[[0.2, 0.0, -0.4], [0.56, -0.12, -0.4], [3.56, -5.12, -0.4]]])
    # deltas: (0.2, 0, -0.4), (0.36, -0.12, 0), (3, -5, 0); u = (d - min)/(max - min)
    # bins:   (6, 5, 4),      (7, 4, 5),        (10, 0, 5)  [third point clamps in x and y]
    expected = torch.tensor([[6, 5, 4, 7, 4, 5, 10, 0, 5]])
    assert torch.equal(tok.encode(hist), expected)
    assert torch.equal(tok.encode(hist, offset=100), expected + 100)
    torch.testing.assert_close(
        tok.decode(expected + 100, offset=100)[:, :2], torch.tensor([[[0.2, 0.0, -0.4], [0.6, -0.2, -0.4]]])
    )


def test_history_tokenizer_roundtrip_in_range():
    tok = DeltaTrajectoryTokenizer.from_config(TokenConfig())
    assert tok.vocab_size == 1000
    half = tok.bin_width / 2  # (4, 4, 10)/999 m
    # 2 m/s on a gentle curve with a slope: oldest point ~3 m behind, so nothing clamps
    t = torch.arange(-15, 1, dtype=torch.float32) * DT
    hist = torch.stack([2.0 * t, 0.05 * t**2, 0.02 * t], dim=-1)[None].repeat(4, 1, 1)
    hist += 0.01 * torch.randn_like(hist)
    ids = tok.encode(hist)
    assert ids.shape == (4, 48) and ids.dtype == torch.long
    assert ids.min() > 0 and ids.max() < 999
    decoded = tok.decode(ids)
    d_in = torch.diff(hist, dim=1, prepend=torch.zeros_like(hist[:, :1]))
    d_out = torch.diff(decoded, dim=1, prepend=torch.zeros_like(decoded[:, :1]))
    assert ((d_out - d_in).abs() <= half + 1e-6).all()
    # positions accumulate at most k+1 half-bins of error at point k
    k = torch.arange(1, 17)[:, None]
    assert ((decoded - hist).abs() <= k * half + 1e-5).all()


def test_history_tokenizer_first_point_clamps():
    tok = DeltaTrajectoryTokenizer.from_config(TokenConfig())
    t = torch.arange(-15, 1, dtype=torch.float32) * DT
    hist = torch.stack([10.0 * t, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)[None]  # 10 m/s
    ids = tok.encode(hist).view(16, 3)
    assert ids[0].tolist() == [0, 500, 500]  # oldest point at x = -15 m clamps to the bottom bin
    assert (ids[1:, 0] == round(5 / 8 * 999)).all()  # every later dx = 1 m
    decoded = tok.decode(ids.view(1, 48))[0]
    assert decoded[0, 0].item() == pytest.approx(-4.0)
    # relative motion survives the clamp, up to 15 accumulated half-bins per axis (a zero delta
    # sits exactly between two bins when num_bins - 1 is odd, so it decodes half a bin off)
    rel_err = (decoded[1:] - decoded[0]) - (hist[0, 1:] - hist[0, 0])
    assert (rel_err.abs() <= 15 * tok.bin_width / 2 + 1e-5).all()
