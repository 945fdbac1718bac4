"""QAM steering head: known answers on small problems, and the lean adjoint against autograd."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.networks import EnsembleMLP, SteeringBatch, VelocityField, gelu_tanh
from lerobot_rl2.heads.qam import SteeringHead, ensemble_std, sigma_schedule


def _train(head: SteeringHead, sample_batch, steps: int, lr: float = 1e-3) -> None:
    opt = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=lr)
    for _ in range(steps):
        loss, _ = head.compute_losses(sample_batch())
        opt.zero_grad()
        loss.backward()  # no global grad clipping: these tests check the method's fixed points
        opt.step()
        head.update_targets()


def test_ensemble_is_k_independent_mlps():
    ens = EnsembleMLP(k=3, in_dim=4, out_dim=2, hidden_dim=8, num_layers=2)
    x = torch.randn(5, 4)
    out = ens(x)
    assert out.shape == (3, 5, 2)
    # member 1 alone, written out by hand, gives the same values
    h = x
    for lin, g, b in zip(ens.hidden, ens.norm_scale, ens.norm_bias, strict=True):
        h = torch.nn.functional.gelu(h @ lin.weight[1] + lin.bias[1], approximate="tanh")
        h = torch.nn.functional.layer_norm(h, (8,), eps=1e-6) * g[1] + b[1]
    torch.testing.assert_close(out[1], h @ ens.out.weight[1] + ens.out.bias[1])
    assert not torch.allclose(out[0], out[1])


def test_chain_mdp_critic_converges_to_discounted_return():
    """States 0..4 move right; reaching state 5 pays 1 and terminates: Q(s) = γ^(4 − s)."""
    torch.manual_seed(0)
    gamma, n = 0.9, 5
    cfg = SteeringConfig(horizon=1, action_dims=1, hidden_dim=32, num_layers=2, num_critics=4, discount=gamma,
                         target_tau=0.02, inv_temperature=0.0, flow_steps=5)  # fmt: skip
    head = SteeringHead(cfg, obs_dim=n + 1)
    eye = torch.eye(n + 1)

    def batch():
        s = torch.randint(0, n, (128,))
        done = s + 1 == n
        return SteeringBatch(obs=eye[s], actions=0.1 * torch.randn(128, 1), chunk_reward=done.float(),
                             next_obs=eye[s + 1], next_mask=(~done).float())  # fmt: skip

    _train(head, batch, steps=1500, lr=3e-3)
    with torch.no_grad():
        q = head.q_values(eye[:n], torch.zeros(n, 1)).mean(0)
    expected = torch.tensor([gamma ** (n - 1 - s) for s in range(n)])
    assert torch.all((q - expected).abs() <= 0.05 * expected), (q, expected)


def test_bandit_actor_matches_tilted_distribution():
    """Gaussian behaviour data, Q(a) = 2a, τ_inv = 0.5: the target is π_β·exp(a). For a Gaussian prior
    N(μ, σ²) that is N(μ + σ², σ²). π_β is the prior *as sampled with 10 Euler steps* (which contracts the
    data's N(0, 1) to σ ≈ 0.88: Euler error of the flow itself, not of QAM), so μ, σ are measured from it.
    20 flow steps: with QAM's 10, the discretized memoryless SDE overshoots the tilted mean by ~15 % here
    (20 steps: within 4 %; the error shrinks with the step count, as it must for a correct implementation)."""
    torch.manual_seed(0)
    cfg = SteeringConfig(horizon=1, action_dims=1, hidden_dim=64, num_layers=2, num_critics=2, inv_temperature=0.5,
                         flow_steps=20, target_tau=0.05)  # fmt: skip
    head = SteeringHead(cfg, obs_dim=1)

    def batch():
        a = torch.randn(256, 1)
        return SteeringBatch(obs=torch.zeros(256, 1), actions=a, chunk_reward=2 * a[:, 0],
                             next_obs=torch.zeros(256, 1), next_mask=torch.zeros(256))  # fmt: skip

    _train(head, batch, steps=1500, lr=2e-3)
    prior = head.sample(torch.zeros(20000, 1), field=head.prior)[:, 0]
    mu, sigma = prior.mean().item(), prior.std().item()
    assert abs(mu) < 0.1 and 0.8 < sigma < 1.05  # a sane BC prior
    samples = head.sample(torch.zeros(20000, 1))[:, 0]
    assert samples.mean().item() == pytest.approx(mu + 0.5 * 2 * sigma**2, rel=0.1), (samples.mean(), mu, sigma)
    assert samples.std().item() == pytest.approx(sigma, rel=0.1), (samples.std(), sigma)


class _Linear(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.w = nn.Parameter(0.3 * torch.randn(d, d))
        self.c = nn.Parameter(torch.randn(d))

    def forward(self, obs, x, s):
        return x @ self.w.T + self.c * float(s)

    def conditioned(self, obs, repeats=1):
        return lambda x, s: self(obs, x, s)


def test_lean_adjoint_equals_autograd_through_the_rollout():
    torch.manual_seed(0)
    cfg = SteeringConfig(horizon=1, action_dims=3, hidden_dim=16, num_layers=1, num_critics=2, flow_steps=6,
                         inv_temperature=0.7)  # fmt: skip
    head = SteeringHead(cfg, obs_dim=2)
    head.target_prior = _Linear(3)
    obs, k, h = torch.randn(4, 2), cfg.flow_steps, 1.0 / cfg.flow_steps
    x0 = torch.randn(4, 3, requires_grad=True)
    xs, x = [], x0
    for i in range(k):  # deterministic rollout with the base drift b(x, s + h) = 2 f(x, s + h) - x / (s + h)
        xs.append(x)
        x.retain_grad()
        s_next = i * h + h
        x = x + h * (2 * head.target_prior(obs, x, s_next) - x / s_next)
    cost = (-cfg.inv_temperature * head.q_values(obs, x, target=True).mean(0)).sum()
    cost.backward()
    terminal = head.terminal_adjoint(obs, x.detach())
    adjs = head.lean_adjoint(obs, [t.detach() for t in xs], terminal)
    for i in range(k):
        torch.testing.assert_close(adjs[i], xs[i].grad, atol=1e-5, rtol=1e-4)
    assert math.isfinite(adjs[0].norm().item())


def test_bc_variant_deploys_the_prior():
    head = SteeringHead(SteeringConfig(algo="bc", hidden_dim=16, num_layers=1, num_critics=2), obs_dim=4)
    assert head.deployed is head.prior
    b = SteeringBatch(torch.randn(8, 4), torch.randn(8, 28), torch.randn(8), torch.randn(8, 4), torch.ones(8))
    _, info = head.compute_losses(b)
    assert "adjoint_loss" not in info and "flow_loss" in info and "critic_loss" in info


def test_cql_is_conservative_and_stays_in_the_data_support():
    """Data actions a ~ U(−0.6, 0.6) with reward a, one step. A plain critic would extrapolate the trend and
    rate a = 0.95 (never seen) highest; CQL must rate it below every in-support action, and its actor must
    stay inside the data's support."""
    from lerobot_rl2.heads import make_steering_head
    from lerobot_rl2.heads.cql import CQLSteeringHead

    torch.manual_seed(0)
    cfg = SteeringConfig(algo="cql", horizon=1, action_dims=1, hidden_dim=64, num_layers=2, num_critics=2,
                         action_clip=1.0, target_tau=0.05, cql_init_temperature=0.05)  # fmt: skip
    head = make_steering_head(cfg, obs_dim=1)
    assert isinstance(head, CQLSteeringHead)

    def batch():
        a = torch.rand(256, 1) * 1.2 - 0.6
        return SteeringBatch(obs=torch.zeros(256, 1), actions=a, chunk_reward=a[:, 0],
                             next_obs=torch.zeros(256, 1), next_mask=torch.zeros(256))  # fmt: skip

    _train(head, batch, steps=1500, lr=1e-3)
    obs = torch.zeros(1, 1)
    with torch.no_grad():
        q = {v: head.value(obs, torch.tensor([[v]])).item() for v in (-0.5, 0.0, 0.5, 0.95)}
        a = head.sample(torch.zeros(2000, 1))
    assert q[0.95] < min(q[-0.5], q[0.0], q[0.5]) - 1.0, q  # out-of-support actions are not over-estimated
    assert (a.abs() <= 0.7).float().mean() > 0.95, a.abs().max()
    with pytest.raises(NotImplementedError):
        head.velocity(obs, a[:1], 0.0)


@pytest.mark.parametrize("algo", ["qam", "cql"])
def test_each_network_gets_its_own_gradient_clip(algo):
    """One param group per online network (no EMA targets), and the optimizer clips each group on its own: a
    critic gradient far over the limit is cut to it while the flow / policy network's gradient is left as is (one
    global clip would have scaled it down with the critic's)."""
    from lerobot_rl2.configuration_rl2 import NetworkClippedAdamConfig
    from lerobot_rl2.heads import make_steering_head
    from lerobot_rl2.heads.networks import network_param_groups

    torch.manual_seed(0)
    head = make_steering_head(SteeringConfig(algo=algo, hidden_dim=16, num_layers=2, num_critics=2), obs_dim=4)
    groups = network_param_groups(head)
    names = [g["name"] for g in groups]
    assert names == (["critic", "prior", "actor"] if algo == "qam" else ["critic", "policy", "other"])
    n_trainable = sum(p.numel() for p in head.parameters() if p.requires_grad)
    assert sum(p.numel() for g in groups for p in g["params"]) == n_trainable
    b = SteeringBatch(torch.randn(32, 4), torch.randn(32, 28), torch.randn(32), torch.randn(32, 4), torch.ones(32))
    head.compute_losses(b)[0].backward()
    for p in head.critic.parameters():  # a critic with huge gradients
        p.grad *= 1e4
    norm = {g["name"]: torch.nn.utils.get_total_norm([p.grad for p in g["params"] if p.grad is not None])
            for g in groups}  # fmt: skip
    before = {g["name"]: [p.grad.clone() for p in g["params"] if p.grad is not None] for g in groups}
    opt = NetworkClippedAdamConfig(lr=0.0, network_clip_norm=1.0).build(groups)
    opt.step()
    assert norm["critic"] > 100
    for g in groups:
        after = [p.grad for p in g["params"] if p.grad is not None]
        scale = min(1.0, 1.0 / (float(norm[g["name"]]) + 1e-6))
        for x, y in zip(before[g["name"]], after, strict=True):
            torch.testing.assert_close(y, x * scale, rtol=1e-4, atol=1e-7)
    assert NetworkClippedAdamConfig().grad_clip_norm == 0  # LeRobot's global clip off: it would couple them again


def test_ensemble_std_has_ddof_zero_as_qam():
    q = torch.tensor([[1.0, 0.0], [3.0, 0.0]])  # two critics, two samples
    assert ensemble_std(q).tolist() == [1.0, 0.0]  # jnp.std: sqrt(mean((q - mean)^2)); ddof 1 would give 1.414
    head = SteeringHead(SteeringConfig(hidden_dim=8, num_critics=2, horizon=1, action_dims=2), obs_dim=3)
    obs, act = torch.randn(5, 3), torch.randn(5, 2)
    qs = head.q_values(obs, act)
    torch.testing.assert_close(head.value(obs, act), qs.mean(0) - head.cfg.pessimism * qs.std(0, correction=0))


@pytest.mark.parametrize("loss", ["critic_loss", "flow_loss"])
def test_chunks_past_the_episode_end_are_left_out_of_the_critic_and_bc_losses(loss):
    """QAM weighs its critic and BC losses by valid[..., -1]: an invalid chunk's data changes nothing, and without
    flags (or with every chunk valid) every sample counts."""
    torch.manual_seed(0)
    head = SteeringHead(SteeringConfig(hidden_dim=16, num_critics=3, horizon=2, action_dims=2), obs_dim=4)
    valid = torch.tensor([1.0, 0.0, 1.0, 0.0])

    def batch(seed: int, valid: torch.Tensor | None) -> SteeringBatch:
        g = torch.Generator().manual_seed(seed)
        b = SteeringBatch(torch.randn(4, 4, generator=g), torch.randn(4, 4, generator=g), torch.randn(4, generator=g),
                          torch.randn(4, 4, generator=g), torch.ones(4), valid=valid)  # fmt: skip
        return b

    def value(b: SteeringBatch) -> float:
        torch.manual_seed(1)  # the losses' own noise (sampled next actions, flow noise and times)
        return getattr(head, loss)(b)[0].item()

    a, other = batch(0, valid), batch(1, valid)
    for field in ("obs", "actions", "chunk_reward", "next_obs"):  # the invalid samples' data replaced
        getattr(other, field)[valid.bool()] = getattr(a, field)[valid.bool()]
    assert value(a) == pytest.approx(value(other), rel=1e-6)
    full = value(batch(0, None))
    assert full == pytest.approx(value(batch(0, torch.ones(4))), rel=1e-6) and full != pytest.approx(value(a))


def _plain_conditioned(self, obs, repeats=1):
    """The flow network evaluated by its plain forward at every call (the latent part recomputed each time)."""
    return lambda x, s: self(obs.repeat(repeats, 1), x, s)


def _plain_critic_conditioned(self, obs):
    """The critic ensemble on the concatenated input (the input gradient through every column)."""
    return lambda a: self(torch.cat([obs, a], dim=-1))


def _textbook_adjoint_matching_loss(self, b):
    """Adjoint matching written step by step as in QAM: the rollout without grad, the terminal adjoint through the
    target critic's forward, then f_θ and f_β evaluated again at every state for the loss."""
    k, h, clip = self.cfg.flow_steps, 1.0 / self.cfg.flow_steps, self.cfg.action_clip
    xs, x = [], torch.randn_like(b.actions)
    with torch.no_grad():
        for i in range(k):
            s = i * h
            xs.append(x)
            if i < k - 1:
                noise = math.sqrt(h) * sigma_schedule(s, h) * torch.randn_like(x)
                x = x + h * (2 * self.actor(b.obs, x, s) - x / (s + h)) + noise
            else:
                x = x + h * self.target_prior(b.obs, x, s)
    a = x.clone().requires_grad_(True)
    q = self.q_values(b.obs, a.clamp(-clip, clip) if clip else a, target=True).mean(0).sum()
    adjs = self.lean_adjoint(b.obs, xs, -self.cfg.inv_temperature * torch.autograd.grad(q, a)[0])
    loss = 0
    for i, x_i in enumerate(xs):
        sig = sigma_schedule(i * h, h)
        with torch.no_grad():
            base = self.target_prior(b.obs, x_i, i * h)
        loss = loss + ((2 * (self.actor(b.obs, x_i, i * h) - base) / sig + sig * adjs[i]) ** 2).sum(-1)
    loss = loss.mean()
    return loss, {"adjoint_loss": loss.item(), "adjoint_norm": adjs[-1].norm(dim=-1).mean().item()}


def test_the_fast_update_gives_the_textbook_losses_and_gradients(monkeypatch):
    """The training step's fast path against a plain one on fixed inputs and noise: the same losses, logged values
    and gradients of every parameter. Fast: the flow networks' and the target critic's first-layer latent part once
    per step (:meth:`VelocityField.conditioned`, :meth:`EnsembleMLP.conditioned`), f_θ's rollout velocities reused
    by the loss. Plain: the plain forward at every call and the loss written step by step."""
    torch.manual_seed(0)
    cfg = SteeringConfig(hidden_dim=32, num_layers=3, num_critics=3, flow_steps=5, inv_temperature=0.5)
    head = SteeringHead(cfg, obs_dim=48)
    d = head.act_dim
    b = SteeringBatch(torch.randn(16, 48), torch.randn(16, d).clamp(-1, 1), -torch.rand(16), torch.randn(16, 48),
                      torch.ones(16), (torch.rand(16) > 0.2).float())  # fmt: skip

    def losses_and_grads():
        torch.manual_seed(1)
        head.zero_grad()
        loss, info = head.compute_losses(b)
        loss.backward()
        return loss.detach(), info, {n: p.grad.clone() for n, p in head.named_parameters() if p.grad is not None}

    fast = losses_and_grads()
    monkeypatch.setattr(VelocityField, "conditioned", _plain_conditioned)
    monkeypatch.setattr(EnsembleMLP, "conditioned", _plain_critic_conditioned)
    monkeypatch.setattr(SteeringHead, "adjoint_matching_loss", _textbook_adjoint_matching_loss)
    plain = losses_and_grads()
    torch.testing.assert_close(fast[0], plain[0], rtol=1e-5, atol=1e-6)
    assert fast[1].keys() == plain[1].keys() and "adjoint_loss" in fast[1]
    for key in fast[1]:
        assert fast[1][key] == pytest.approx(plain[1][key], rel=1e-4, abs=1e-6), key
    assert fast[2].keys() == plain[2].keys()
    assert {n.split(".")[0] for n in fast[2]} == {"critic", "prior", "actor"}
    for name in fast[2]:
        torch.testing.assert_close(fast[2][name], plain[2][name], rtol=1e-4, atol=1e-6, msg=name)


def test_conditioned_critic_equals_its_forward_on_the_concatenation():
    torch.manual_seed(0)
    critic = EnsembleMLP(3, 6 + 4, 1, hidden_dim=16, num_layers=2)
    obs, a = torch.randn(5, 6), torch.randn(5, 4, requires_grad=True)
    got, want = critic.conditioned(obs)(a), critic(torch.cat([obs, a], dim=-1))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    (g_got,), (g_want,) = torch.autograd.grad(got.sum(), a), torch.autograd.grad(want.sum(), a)
    torch.testing.assert_close(g_got, g_want, rtol=1e-5, atol=1e-6)


def test_conditioned_field_stacks_repeats_of_the_batch():
    torch.manual_seed(0)
    field = VelocityField(obs_dim=6, act_dim=4, hidden_dim=16, num_layers=2)
    obs, x, s = torch.randn(3, 6), torch.randn(2 * 3, 4), torch.rand(2 * 3, 1)
    torch.testing.assert_close(field.conditioned(obs, 2)(x, s), field(obs.repeat(2, 1), x, s), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(field.conditioned(obs)(x[:3], 0.3), field(obs, x[:3], 0.3), rtol=1e-5, atol=1e-6)


def test_target_update_is_the_per_tensor_ema_bit_for_bit():
    torch.manual_seed(0)
    head = SteeringHead(SteeringConfig(hidden_dim=16, num_layers=2, num_critics=2), obs_dim=8)
    for p in [*head.critic.parameters(), *head.prior.parameters()]:
        p.data.add_(torch.randn_like(p))
    pairs = [(head.critic, head.target_critic), (head.prior, head.target_prior)]
    want = [
        tp.detach().clone().lerp_(p.detach(), head.cfg.target_tau)
        for online, target in pairs
        for p, tp in zip(online.parameters(), target.parameters(), strict=True)
    ]
    head.update_targets()
    got = [tp for _, target in pairs for tp in target.parameters()]
    assert len(got) == len(want) and all(torch.equal(a, b) for a, b in zip(got, want, strict=True))


def test_sigmoid_form_gelu_equals_torch_tanh_gelu_forward_and_backward():
    x = torch.cat([3 * torch.randn(4000, generator=torch.Generator().manual_seed(0)), torch.linspace(-40, 40, 801)])
    x.requires_grad_(True)
    grad = torch.randn_like(x)
    got, want = gelu_tanh(x), torch.nn.functional.gelu(x, approximate="tanh")
    torch.testing.assert_close(got, want, rtol=1e-5, atol=2e-6)
    (g_got,), (g_want,) = torch.autograd.grad(got, x, grad), torch.autograd.grad(want, x, grad)
    torch.testing.assert_close(g_got, g_want, rtol=1e-5, atol=2e-6)
    assert torch.isfinite(g_got).all()
