import dataclasses

import pytest
import torch

from rune.sac import SAC, SAC_PROFILES, Batch, SACConfig

SMALL = SACConfig(hidden=32, n_hidden_layers=2, batch_size=64)


def _batch(seed: int, size: int = 64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(size, 5, generator=g),
        act=torch.rand(size, 2, generator=g) * 2 - 1,
        next_obs=torch.randn(size, 5, generator=g),
        ext_reward=torch.randn(size, generator=g),
        int_reward=torch.rand(size, generator=g),
        not_done=torch.ones(size),
    )


def _agent(seed: int = 0, config: SACConfig = SMALL) -> SAC:
    return SAC(5, 2, config, torch.device("cpu"), seed=seed)


def test_critic_update_lowers_the_loss_on_a_fixed_batch() -> None:
    agent, batch = _agent(), _batch(0)
    first = agent.update_critic(batch, beta=0.1).critic_loss
    for _ in range(30):
        last = agent.update_critic(batch, beta=0.1).critic_loss
    assert last < first


def test_intrinsic_reward_enters_the_target_scaled_by_beta() -> None:
    batch = dataclasses.replace(_batch(0), int_reward=torch.full((64,), 2.0))
    plain = _agent().update_critic(batch, beta=0.0).target_mean
    bonus = _agent().update_critic(batch, beta=0.5).target_mean
    assert abs((bonus - plain) - 1.0) < 1e-5


def test_same_seed_same_parameters_after_updates() -> None:
    def train(seed: int) -> list[torch.Tensor]:
        agent = _agent(seed)
        for i in range(5):
            agent.update(_batch(i), beta=0.05)
        return [p.detach().clone() for p in [*agent.actor.parameters(), *agent.critic.parameters()]]

    a, b, c = train(0), train(0), train(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_actor_step_leaves_critic_weights_and_gradients_alone() -> None:
    agent = _agent()
    before = [p.detach().clone() for p in agent.critic.parameters()]
    agent.update_actor_and_alpha(_batch(0))
    assert all(torch.equal(p, q) for p, q in zip(agent.critic.parameters(), before, strict=True))
    assert all(p.grad is None for p in agent.critic.parameters())


def test_actions_are_bounded_and_log_std_respects_its_bounds() -> None:
    agent = _agent()
    obs = torch.randn(256, 5) * 100
    actions = agent.act(obs)
    assert actions.abs().max() <= 1.0
    _, log_std = agent.actor.distribution(obs)
    assert log_std.min() >= SMALL.log_std_min - 1e-5 and log_std.max() <= SMALL.log_std_max + 1e-5


def test_log_prob_is_the_squashed_gaussian_density() -> None:
    agent = _agent()
    obs = torch.randn(64, 5)
    action, log_prob = agent.actor.sample(obs, torch.Generator().manual_seed(0))
    mean, log_std = agent.actor.distribution(obs)
    squashed = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    # Away from the edges, where float32 tanh is invertible enough for torch's reference.
    inside = action.abs().amax(-1) < 0.99
    expected = squashed.log_prob(action).sum(-1)
    torch.testing.assert_close(log_prob[inside], expected[inside], rtol=1e-4, atol=1e-3)
    assert inside.sum() > 32


def test_checkpoint_round_trip_continues_identically(tmp_path) -> None:
    agent = _agent()
    for i in range(3):
        agent.update(_batch(i))
    agent.save(tmp_path / "agent.pt")
    restored = _agent(seed=99)
    restored.load(tmp_path / "agent.pt")
    a = agent.update(_batch(7))
    b = restored.update(_batch(7))
    assert a == b
    assert torch.equal(agent.log_alpha, restored.log_alpha)


def test_reset_critic_keeps_the_actor() -> None:
    agent = _agent()
    actor = [p.detach().clone() for p in agent.actor.parameters()]
    critic = [p.detach().clone() for p in agent.critic.parameters()]
    agent.reset_critic()
    assert all(torch.equal(p, q) for p, q in zip(agent.actor.parameters(), actor, strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(agent.critic.parameters(), critic, strict=True))


def test_actor_and_critics_start_as_pytorch_sac_does_orthogonal_with_zero_biases() -> None:
    agent = SAC(11, 3, SACConfig(hidden=32, n_hidden_layers=2), torch.device("cpu"), seed=0)
    for net in (agent.actor.net, agent.critic, agent.critic_target):
        for weight, bias in zip(net.weights, net.biases, strict=True):
            for member in weight.detach():  # (in, out): nn.Linear's (out, in) weight, transposed
                small = min(member.shape)
                gram = member.T @ member if member.shape[0] >= member.shape[1] else member @ member.T
                torch.testing.assert_close(gram, torch.eye(small), atol=1e-5, rtol=0)
            assert torch.count_nonzero(bias) == 0
    agent.reset_critic()
    torch.testing.assert_close(agent.critic.biases[0].detach(), torch.zeros_like(agent.critic.biases[0]))


def test_sb3s_choices_start_layers_as_nn_linear_clip_the_log_std_and_keep_the_temperatures_gradient() -> None:
    config = dataclasses.replace(
        SMALL, init="linear", log_std_bound="clip", log_std_min=-20.0, alpha_loss="log-alpha",
        alpha_betas=(0.9, 0.999), adam_betas=(0.5, 0.999),
    )  # fmt: skip
    agent = _agent(config=config)
    # nn.Linear's default: weights and biases uniform within 1/sqrt(fan_in), biases not zero.
    for weight, bias in zip(agent.actor.net.weights, agent.actor.net.biases, strict=True):
        bound = 1 / weight.shape[1] ** 0.5
        assert weight.abs().max() <= bound and bias.abs().max() <= bound and torch.count_nonzero(bias) > 0
    # Clipped, not squashed: inside the bounds the raw output is the log std itself.
    obs = torch.randn(256, 5) * 100
    raw = agent.actor.net(obs)[0].chunk(2, dim=-1)[1]
    _, log_std = agent.actor.distribution(obs)
    torch.testing.assert_close(log_std, raw.clamp(-20.0, 2.0))
    assert (raw > 2.0).any() and log_std.max() == 2.0
    # Only the temperature's optimiser takes alpha_betas.
    assert agent.alpha_opt.param_groups[0]["betas"] == (0.9, 0.999)
    assert agent.actor_opt.param_groups[0]["betas"] == (0.5, 0.999)
    # SB3's loss: d loss / d log alpha = mean(-log pi - target), whatever alpha is; pytorch_sac's
    # scales it by alpha.
    grads = {}
    for loss in ("alpha", "log-alpha"):
        for temperature in (1.0, 0.01):
            one = _agent(config=dataclasses.replace(config, alpha_loss=loss, init_temperature=temperature))
            stats = one.update_actor_and_alpha(_batch(0))
            assert one.last_actor_stats == stats
            grads[loss, temperature] = (one.log_alpha.grad.item(), stats.entropy)
    for loss, scale in (("alpha", 0.01), ("log-alpha", 1.0)):
        (big, entropy), (small, _) = grads[loss, 1.0], grads[loss, 0.01]
        assert big == pytest.approx(entropy + 2.0, rel=1e-4)  # mean(-log pi) minus the target, -act_dim
        assert small == pytest.approx(scale * big, rel=1e-4)


def test_options_a_learner_cannot_use_are_refused_with_the_choices() -> None:
    with pytest.raises(ValueError, match="unknown log-std bound 'soft': choose one of tanh, clip"):
        SACConfig(log_std_bound="soft")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown alpha loss"):
        SACConfig(alpha_loss="beta")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown init 'xavier'"):
        SACConfig(init="xavier")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must be below"):
        SACConfig(log_std_min=2.0, log_std_max=2.0)


def test_profiles_name_the_sizes_and_explicit_sizes_override_them() -> None:
    import tyro

    from app.config import ServeConfig

    assert SACConfig().sizes == (256, 3, 512)
    assert SACConfig(profile="cpu").sizes == SAC_PROFILES["cpu"]
    assert SACConfig(profile="cpu", hidden=64).sizes == (64, *SAC_PROFILES["cpu"][1:])
    assert tyro.cli(ServeConfig, args=[]).train.sac.sizes == SAC_PROFILES["paper"]  # the study's choice
    assert tyro.cli(ServeConfig, args=["--sac.profile", "cpu"]).train.sac.sizes == SAC_PROFILES["cpu"]
    agent = SAC(11, 3, SACConfig(profile="cpu", hidden=16), torch.device("cpu"), seed=0)
    assert len(agent.actor.net.weights) == SAC_PROFILES["cpu"][1] + 1
    with pytest.raises(ValueError, match="unknown SAC profile 'gpu'"):
        SACConfig(profile="gpu")  # type: ignore[arg-type]


def test_bfloat16_hidden_layers_keep_float32_outputs_close_to_float32_and_still_learn() -> None:
    exact, low = _agent(), _agent(config=dataclasses.replace(SMALL, hidden_dtype="bfloat16"))
    batch = _batch(0)
    inputs = torch.cat([batch.obs, batch.act], -1)
    q_exact, q_low = exact.critic(inputs), low.critic(inputs)
    assert q_low.dtype == torch.float32
    assert torch.allclose(q_low, q_exact, rtol=0.05, atol=0.05 * q_exact.abs().mean().item())
    before = [p.detach().clone() for p in low.critic.parameters()]
    losses = [low.update(batch)[0].critic_loss for _ in range(50)]
    assert all(p.dtype == torch.float32 for p in low.critic.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(before, low.critic.parameters(), strict=True))
    assert losses[-1] < losses[0]
