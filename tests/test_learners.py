"""The learner's critic kinds (`--sac.critic`), observation normalisation, update ratio and policy
delay: their maths on fixed batches, checkpoints, PEBBLE's critic reset, and that each learns."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from test_learning import _random_policy_return

from rune import metrics
from rune.config import ConfigError, TrainConfig, validate
from rune.experiment import read_metrics
from rune.nets import RunningNorm, StackedBatchRenorm
from rune.presets import LEARNERS
from rune.rundir import RunDir
from rune.sac import CRITICS, SAC, Batch, SACConfig
from rune.train import run_training
from teachers import labeller_for

CROSSQ = SACConfig(
    critic="crossq", hidden=32, n_hidden_layers=2, batch_size=64, critic_lr=1e-3, actor_lr=1e-3,
    adam_betas=(0.5, 0.999), policy_delay=3,
)  # fmt: skip
CROSSQ_ACTOR = dataclasses.replace(CROSSQ, actor_norm="batch-renorm")
"""CrossQ with sb3-contrib's actor too (`--sac.actor-norm batch-renorm`)."""
KINDS = {
    "mlp": SACConfig(hidden=32, n_hidden_layers=2, batch_size=64),
    "layernorm": SACConfig(critic="layernorm", hidden=32, n_hidden_layers=2, batch_size=64),
    "simba": SACConfig(critic="simba", obs_norm=True, hidden=16, n_hidden_layers=2, batch_size=64),
    "crossq": CROSSQ,
}


def _batch(seed: int, size: int = 64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(size, 5, generator=g) * 3 + 1,
        act=torch.rand(size, 2, generator=g) * 2 - 1,
        next_obs=torch.randn(size, 5, generator=g) * 3 + 1,
        ext_reward=torch.randn(size, generator=g),
        int_reward=torch.rand(size, generator=g),
        not_done=torch.ones(size),
    )


def _agent(config: SACConfig, seed: int = 0) -> SAC:
    return SAC(5, 2, config, torch.device("cpu"), seed=seed)


def _parameters(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_every_kind_is_in_the_registry() -> None:
    assert set(KINDS) == set(CRITICS)


@pytest.mark.parametrize("kind", KINDS)
def test_each_critic_fits_a_fixed_batch_and_maps_batches_to_twin_values(kind: str) -> None:
    agent, batch = _agent(KINDS[kind]), _batch(0)
    assert agent.critic(torch.cat([batch.obs, batch.act], -1)).shape == (2, 64, 1)
    first = agent.update_critic(batch, beta=0.1).critic_loss
    for _ in range(40):
        last = agent.update_critic(batch, beta=0.1).critic_loss
    assert last < first


@pytest.mark.parametrize("kind", KINDS)
def test_the_bonus_enters_every_kinds_target_scaled_by_beta(kind: str) -> None:
    batch = dataclasses.replace(_batch(0), int_reward=torch.full((64,), 2.0))
    plain = _agent(KINDS[kind]).update_critic(batch, beta=0.0).target_mean
    bonus = _agent(KINDS[kind]).update_critic(batch, beta=0.5).target_mean
    assert abs((bonus - plain) - 1.0) < 1e-5


@pytest.mark.parametrize("kind", [*KINDS, "crossq-actor"])
def test_each_kind_continues_identically_from_a_checkpoint(kind: str, tmp_path: Path) -> None:
    config = {**KINDS, "crossq-actor": CROSSQ_ACTOR}[kind]
    agent = _agent(config)
    for i in range(4):
        agent.update(_batch(i), beta=0.05)
    agent.save(tmp_path / "agent.pt")
    restored = _agent(config, seed=99)
    restored.load(tmp_path / "agent.pt")
    for i in (7, 8, 9):
        assert agent.update(_batch(i), beta=0.05) == restored.update(_batch(i), beta=0.05)
    probe = _batch(11).obs
    torch.testing.assert_close(agent.act(probe, deterministic=True), restored.act(probe, deterministic=True))


def test_crossq_has_no_target_and_takes_batch_statistics_of_both_halves_of_its_batch() -> None:
    agent, batch = _agent(CROSSQ), _batch(0)
    assert agent.critic_target is None
    agent.update_critic(batch, beta=0.0)
    first = next(m for m in agent.critic.modules() if isinstance(m, StackedBatchRenorm))
    with torch.no_grad():
        next_act, _ = _agent(CROSSQ).actor.sample(batch.next_obs, _agent(CROSSQ).generator)
    joint = torch.cat([torch.cat([batch.obs, batch.act], -1), torch.cat([batch.next_obs, next_act], -1)])
    # The input layer's running mean moved 1% of the way to the mean over current and next
    # state-actions together: the next half was in the batch, under the same statistics.
    torch.testing.assert_close(first.running_mean[0, 0], 0.01 * joint.mean(0), atol=1e-6, rtol=1e-5)
    assert int(first.steps) == 1
    assert not agent.critic.training  # the actor's step reads the running statistics


def test_at_terminal_transitions_the_target_is_the_reward_alone() -> None:
    agent, batch = _agent(CROSSQ), dataclasses.replace(_batch(0), not_done=torch.zeros(64))
    stats = agent.update_critic(batch, beta=0.0)
    assert stats.target_mean == pytest.approx(float(batch.ext_reward.mean()), abs=1e-6)


@pytest.mark.parametrize("kind", ["mlp", "crossq", "crossq-actor"])
def test_the_target_bootstraps_from_the_next_state_and_the_actors_next_action(kind: str) -> None:
    # Recomputed here from the batch: r_ext + beta * r_int + gamma * (min Q(s', a') - alpha log pi(a'|s')),
    # a' drawn by the actor for s', Q the target critics or, for CrossQ, the online ones in the
    # joint pass. Fails if the target reads another state-action (measured: the current one, which
    # still beats a random policy on reach).
    config = {**KINDS, "crossq-actor": CROSSQ_ACTOR}[kind]
    agent, twin, batch = _agent(config), _agent(config), _batch(0)
    for i in range(3):  # away from the start, where both critics' values are near zero
        agent.update(_batch(i + 1))
        twin.update(_batch(i + 1))
    stats = agent.update_critic(batch, beta=0.5)
    with torch.no_grad():
        next_act, next_log_prob = twin.actor.sample(batch.next_obs, twin.generator)
        current = torch.cat([batch.obs, batch.act], -1)
        following = torch.cat([batch.next_obs, next_act], -1)
        if twin.critic_target is None:
            twin.critic.train()
            next_q = twin.critic(torch.cat([current, following]))[:, len(current) :].squeeze(-1)
        else:
            next_q = twin.critic_target(following).squeeze(-1)
        soft_v = next_q.amin(0) - twin.alpha * next_log_prob
        target = batch.ext_reward + 0.5 * batch.int_reward + config.gamma * soft_v
    assert stats.target_mean == pytest.approx(float(target.mean()), rel=1e-5, abs=1e-6)


def test_an_actors_batch_renorm_learns_its_statistics_in_the_actors_step_only() -> None:
    # sb3-contrib's CrossQ: the actor's layers normalise by the batch in its own step, and by their
    # running statistics when it acts and when it draws the next actions of the critic's step.
    agent, batch = _agent(CROSSQ_ACTOR), _batch(0)
    first = next(m for m in agent.actor.modules() if isinstance(m, StackedBatchRenorm))
    agent.act(batch.obs)
    agent.update_critic(batch, beta=0.0)
    assert int(first.steps) == 0 and torch.equal(first.running_mean, torch.zeros_like(first.running_mean))
    agent.update_actor_and_alpha(batch)
    assert int(first.steps) == 1
    torch.testing.assert_close(first.running_mean[0, 0], 0.01 * batch.obs.mean(0), atol=1e-6, rtol=1e-5)
    assert not agent.actor.training
    with torch.no_grad():  # acting reads the running statistics: not the batch's
        agent.actor.train()
        on_batch = torch.tanh(agent.actor.distribution(batch.obs)[0])
        agent.actor.eval()
    assert not torch.allclose(agent.act(batch.obs, deterministic=True), on_batch, atol=1e-3)
    with pytest.raises(ValueError, match="unknown actor norm"):
        SACConfig(actor_norm="layer")  # type: ignore[arg-type]


def test_the_actor_steps_every_policy_delay_critic_steps() -> None:
    agent = _agent(CROSSQ)
    changed = []
    for i in range(6):
        before = _parameters(agent.actor)
        _, actor = agent.update(_batch(i))
        moved = not all(torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(), strict=True))
        changed.append(moved)
        assert (actor is not None) == moved
    assert changed == [False, False, True, False, False, True]


def test_observation_statistics_are_those_of_every_batch_and_the_actor_sees_them() -> None:
    agent = _agent(KINDS["simba"])
    batches = [_batch(i) for i in range(3)]
    for batch in batches:
        agent.update(batch)
    seen = torch.cat([b.obs for b in batches]).double().numpy()
    assert agent.obs_norm is not None
    np.testing.assert_allclose(agent.obs_norm.mean.numpy(), seen.mean(0), rtol=1e-5)
    np.testing.assert_allclose(agent.obs_norm.var.numpy(), seen.var(0), rtol=1e-4)
    obs = batches[0].obs
    with torch.no_grad():
        expected = torch.tanh(agent.actor.distribution(agent.obs_norm(obs))[0])
    torch.testing.assert_close(agent.act(obs, deterministic=True), expected)


def test_running_norm_merges_batches_exactly() -> None:
    norm, rng = RunningNorm(3), np.random.default_rng(0)
    parts = [rng.normal(2.0, 5.0, (n, 3)).astype(np.float32) for n in (7, 50, 1)]
    for part in parts:
        norm.update(torch.from_numpy(part))
    whole = np.concatenate(parts).astype(np.float64)
    np.testing.assert_allclose(norm.mean.numpy(), whole.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), whole.var(0), rtol=1e-4)


def test_pebbles_critic_reset_also_resets_batch_statistics_and_keeps_observation_ones() -> None:
    # With sb3-contrib's batch-renormalised actor: the actor's own statistics are the actor's, and
    # PEBBLE resets the critics alone.
    config = dataclasses.replace(CROSSQ_ACTOR, obs_norm=True)
    agent = _agent(config)
    for i in range(4):
        agent.update(_batch(i))
    actor = {name: value.clone() for name, value in agent.actor.state_dict().items()}
    obs_mean, log_alpha = agent.obs_norm.mean.clone(), agent.log_alpha.detach().clone()  # type: ignore[union-attr]
    actor_norms = [m for m in agent.actor.modules() if isinstance(m, StackedBatchRenorm)]
    assert actor_norms and all(int(layer.steps) > 0 for layer in actor_norms)
    agent.reset_critic()
    for layer in (m for m in agent.critic.modules() if isinstance(m, StackedBatchRenorm)):
        assert int(layer.steps) == 0 and torch.equal(layer.running_mean, torch.zeros_like(layer.running_mean))
    assert all(torch.equal(actor[name], value) for name, value in agent.actor.state_dict().items())
    assert torch.equal(agent.obs_norm.mean, obs_mean)  # type: ignore[union-attr]
    assert torch.equal(agent.log_alpha.detach(), log_alpha)


def test_a_reset_from_a_batch_starts_the_critics_statistics_at_the_replays() -> None:
    # The actor climbs the critic in eval mode (running statistics) while the critic is fitted in
    # training mode (batch statistics). Reset from the replay, the two agree from the first update;
    # reset to mean 0 and variance 1, as without the batch, they are different functions.
    agent = _agent(CROSSQ)
    for i in range(3):
        agent.update(_batch(i))
    replay = _batch(10, size=512)
    with torch.no_grad():  # `update_critic`'s joint batch: current and next state-actions
        next_act, _ = agent.actor.sample(replay.next_obs, torch.Generator().manual_seed(1))
    state_actions = torch.cat(
        [torch.cat([replay.obs, replay.act], -1), torch.cat([replay.next_obs, next_act], -1)]
    )

    def train_and_eval_values() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            agent.critic.train()
            trained = agent.critic(state_actions)
            agent.critic.eval()
            return trained, agent.critic(state_actions)

    def relative_gap() -> float:
        trained, evaluated = train_and_eval_values()
        return float((evaluated - trained).norm() / trained.norm())

    agent.reset_critic()
    assert relative_gap() > 0.5  # measured: 0.85
    agent.reset_critic(replay)
    assert relative_gap() < 0.1  # measured: 0.03 (the reset sampled its own next actions)
    assert not agent.critic.training
    norms = [m for m in agent.critic.modules() if isinstance(m, StackedBatchRenorm)]
    assert norms and all(layer.momentum == 0.01 for layer in norms)
    assert not _agent(KINDS["mlp"]).resets_from_batch


def test_bad_learner_options_are_refused_naming_the_flag() -> None:
    with pytest.raises(ConfigError, match=r"--sac\.updates-per-step"):
        validate(TrainConfig(sac=SACConfig(updates_per_step=0)))
    with pytest.raises(ConfigError, match=r"--sac\.hidden-dtype bfloat16 applies to the mlp critic only"):
        validate(TrainConfig(sac=SACConfig(critic="crossq", hidden_dtype="bfloat16")))
    with pytest.raises(ValueError, match="unknown critic"):
        SACConfig(critic="transformer")  # type: ignore[arg-type]


LEARNS = TrainConfig(
    task="reach-v3", goals="mt1", method="task-reward", steps=3000, seed_steps=500, max_episode_steps=50,
    eval_every=3000, eval_episodes=10, checkpoint_every=100_000, epic_samples=0, progress=False, threads=1,
)  # fmt: skip


SB3_CHOICES = {
    name.removeprefix("sac."): value
    for name, value in LEARNERS["crossq-sb3"].items()
    if name not in LEARNERS["crossq"]
}
"""sb3-contrib's CrossQ choices beyond `--learner crossq`: what `--learner crossq-sb3` adds."""


@pytest.mark.parametrize(
    "options", [{"actor_norm": "none"}, {"actor_norm": "batch-renorm"}], ids=["none", "batch-renorm"]
)
def test_crossq_beats_a_random_policy_on_reach(options: dict[str, object], tmp_path: Path) -> None:
    # Seed 1 at 3000 steps, against a random policy's 67: 111 on the AMD EPYC (Zen 3) and 120 on the
    # Intel Xeon (AVX-512), and 233 and 154 with the actor's batch renorm. Reach rewards each step
    # for nearing the goal, so a learner that gets its target wrong can still beat a random policy
    # here (a target at the current state-action, seed 1: 96 and 149); the target's own test above
    # is the one that catches that. `crossq-sb3`'s further choices are left out: starting at
    # temperature 1, they beat 1.3 times a random policy on 3 of seeds 0-4 at 3000 steps on the
    # Intel machine (0.85-2.71 times) and 4 of 5 at 5000, too few for a one-seed check; their maths
    # has its tests in test_sac.py, and their learning is the learner study's (BENCHMARKS.md).
    sac = dataclasses.replace(CROSSQ, hidden=64, batch_size=128, **options)  # type: ignore[arg-type]
    config = dataclasses.replace(LEARNS, sac=sac, run_dir=tmp_path / "run", seed=1)
    run_training(config, labeller_for)
    learned = read_metrics(RunDir(tmp_path / "run").metrics)[metrics.EVAL_RETURN][config.steps]
    assert learned > 1.3 * _random_policy_return(config, config.eval_episodes)


@pytest.mark.parametrize("options", [{}, SB3_CHOICES], ids=["crossq", "crossq-sb3"])
def test_pebble_and_rune_run_unchanged_with_crossq(options: dict[str, object], tmp_path: Path) -> None:
    sac = dataclasses.replace(CROSSQ, updates_per_step=2, **options)  # type: ignore[arg-type]
    config = TrainConfig(
        task="reach-v3", goals="mt1", method="rune", feedback=20, steps=700, seed_steps=200, unsup_steps=200,
        session_interval=200, session_size=10, segment_length=10, max_episode_steps=50, eval_every=700,
        eval_episodes=1, checkpoint_every=100_000, ensemble_size=2, epic_samples=0, progress=False, threads=1,
        reset_updates=5, sac=sac, run_dir=tmp_path / "run",
    )  # fmt: skip
    run_training(config, labeller_for)
    logged = read_metrics(RunDir(tmp_path / "run").metrics)
    assert max(logged[metrics.EVAL_RETURN]) == 700
    assert logged[metrics.LABELS][max(logged[metrics.LABELS])] == 20
