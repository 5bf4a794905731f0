"""The trained policy as a file: export a run's latest actor, load it as `obs -> action`.

    rune export runs/door-close-v3-rune-s0 --policy policy.safetensors

    policy = load_policy("policy.safetensors")            # deterministic: tanh of the mean
    action = policy(obs)                                  # (39,) -> (4,), or (B, 39) -> (B, 4)

A policy file (`rune.weights`) holds the SAC actor's layers, `net.weights.{i}` (1, in, out) and
`net.biases.{i}` (1, 1, out) (`net.layers.weights.{i}` and `net.layers.biases.{i}` where the actor
has batch renormalisation, `--sac.actor-norm batch-renorm`, with each layer's input statistics
and affine map in `net.norms.{i}.*`), and, where the run standardised observations
(`--sac.obs-norm`), `obs_norm.mean` and `obs_norm.var`; its JSON record holds `PolicyFileInfo`'s
fields and `model`, the maths in words. Actions are `tanh(mean)` (deterministic) or
`tanh(mean + std * noise)` (sampled), with `mean, log_std` the two halves of the network's output
and `log_std` squashed into `[log_std_min, log_std_max]` as in training, so the file acts exactly
as the run's agent does.
"""

from __future__ import annotations

import dataclasses
import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rune.nets import RunningNorm, StackedBatchRenorm
from rune.sac import Actor, SACConfig
from rune.trained import TrainedRun, TrainedRunError, read_trained_run
from rune.weights import WeightsFileError, check_suffix, known_fields, load_weights, save_weights

POLICY_FORMAT = "rune-policy"
"""The `format` of a policy file's record."""
POLICY_FORMAT_VERSION = 3
"""Version of the policy file's layout; a loader refuses newer files. Version 2 added actors with
batch renormalisation, version 3 actors whose log std is clipped (`log_std_bound`). A file is
written at the oldest version that describes it, so a plain actor's is still version 1, which older
rune reads."""

_LAYERS: dict[str, str] = {
    "none": " h = relu(h @ net.weights.i[0] + net.biases.i[0]) for each hidden layer, the last layer"
    " without relu;",
    "batch-renorm": " before each layer i, h = (h - net.norms.i.running_mean[0])"
    " / sqrt(net.norms.i.running_var[0] + actor_norm_eps) * net.norms.i.scale[0] + net.norms.i.bias[0];"
    " then h = relu(h @ net.layers.weights.i[0] + net.layers.biases.i[0]), the last layer without relu;",
}
"""The hidden layers' part of the `model` text, for each `actor_norm`."""
_LOG_STD: dict[str, str] = {
    "tanh": " log_std = log_std_min + (log_std_max - log_std_min) * (tanh(u) + 1) / 2;",
    "clip": " log_std = clip(u, log_std_min, log_std_max);",
}
"""The log std's part of the `model` text, for each `log_std_bound`."""


def model_description(actor_norm: str, log_std_bound: str) -> str:
    """The record's `model` entry: how the tensors compute an action, for readers outside rune."""
    return (
        "x = (obs - obs_norm.mean) / sqrt(obs_norm.var + obs_norm_eps) if obs_norm else obs;"
        + _LAYERS[actor_norm]
        + " mean, u = split(h, 2);"
        + _LOG_STD[log_std_bound]
        + " action = tanh(mean) (deterministic) or tanh(mean + exp(log_std) * normal noise) (sampled)"
    )


def _format_version(info: PolicyFileInfo) -> int:
    """The oldest layout version that describes the file."""
    if info.log_std_bound != "tanh":
        return 3
    return 1 if info.actor_norm == "none" else 2


@dataclasses.dataclass(frozen=True)
class PolicyFileInfo:
    """What a policy file says beside its weights: the actor's sizes and where it came from."""

    obs_dim: int
    """Observation size the policy takes."""
    act_dim: int
    """Action size it returns (each entry in [-1, 1])."""
    hidden: int
    """Units per hidden layer."""
    n_hidden_layers: int
    """Hidden layers."""
    log_std_min: float
    """Lower bound of the log standard deviation."""
    log_std_max: float
    """Upper bound of the log standard deviation."""
    obs_norm: bool
    """Whether observations are standardised by the file's `obs_norm.mean` and `obs_norm.var`."""
    obs_norm_eps: float = 1e-8
    """Added to the variance before its square root."""
    actor_norm: str = "none"
    """The actor's normalisation (`--sac.actor-norm`): `none`, or `batch-renorm`."""
    actor_norm_eps: float = 1e-3
    """With `batch-renorm`: added to each layer's running variance before its square root."""
    log_std_bound: str = "tanh"
    """How the log std is kept within its bounds (`--sac.log-std-bound`): `tanh`, or `clip`."""
    algorithm: str = "sac"
    """The RL algorithm that trained the actor."""
    task: str | None = None
    """The task the run learned."""
    goals: str | None = None
    """The run's environment protocol (`paper`: goal hidden, the observation's last three entries zero)."""
    max_episode_steps: int | None = None
    """The run's episode length."""
    run_id: str | None = None
    """The run the actor comes from."""
    env_step: int | None = None
    """The run's environment step at the checkpoint exported."""
    last_success: float | None = None
    """The success rate of the run's latest evaluation before that checkpoint."""
    created_at: str | None = None
    """ISO 8601 UTC time the file was written."""


class FilePolicy:
    """A loaded policy: call it on observations for actions (float32 in, float32 out).

    Use `load_policy`; `info` says what the file said.
    """

    def __init__(
        self,
        actor: Actor,
        obs_norm: RunningNorm | None,
        info: PolicyFileInfo,
        deterministic: bool,
        generator: torch.Generator | None,
    ) -> None:
        self.actor, self.obs_norm, self.info = actor, obs_norm, info
        self.deterministic, self._generator = deterministic, generator

    @torch.inference_mode()
    def __call__(self, obs: Any) -> np.ndarray:
        """Actions for observations: (obs_dim,) -> (act_dim,), or (B, obs_dim) -> (B, act_dim)."""
        array = np.asarray(obs, np.float32)
        if array.shape[-1:] != (self.info.obs_dim,) or array.ndim > 2:
            raise ValueError(
                f"this policy takes observations of shape ({self.info.obs_dim},) or "
                f"(B, {self.info.obs_dim}), not {array.shape}"
            )
        x = torch.from_numpy(array.reshape(-1, self.info.obs_dim))
        if self.obs_norm is not None:
            x = self.obs_norm(x)
        actions = self.actor.act(x, self._generator, self.deterministic).numpy()
        return actions.reshape(*array.shape[:-1], self.info.act_dim)


def load_policy(
    path: str | Path, deterministic: bool = True, rng: np.random.Generator | None = None
) -> FilePolicy:
    """The policy in a file written by `rune export --policy`.

    Args:
        path: The policy file.
        deterministic: Act with the distribution's mode, `tanh(mean)` (as rune evaluates); False
            samples actions, as rune's training does.
        rng: Seeds the sampling noise; required when sampling.

    Raises:
        WeightsFileError: The file is missing, malformed, or not a policy file.
        ValueError: Sampling without `rng`.
    """
    loaded = load_weights(Path(path), POLICY_FORMAT, POLICY_FORMAT_VERSION)
    try:
        info = PolicyFileInfo(**known_fields(PolicyFileInfo, loaded.record))
    except TypeError as error:
        raise WeightsFileError(f"{path} has an incomplete policy record ({error})") from None
    return _policy(loaded.tensors, info, deterministic, rng, str(path))


def policy_of_run(
    run: TrainedRun, deterministic: bool = True, rng: np.random.Generator | None = None
) -> FilePolicy:
    """A run's latest actor (`read_trained_run`), as `load_policy` loads its exported file.

    Raises:
        TrainedRunError: Not a SAC run.
    """
    tensors, info = policy_from_run(run)
    return _policy(tensors, info, deterministic, rng, run.run_id)


def _policy(
    tensors: dict[str, torch.Tensor],
    info: PolicyFileInfo,
    deterministic: bool,
    rng: np.random.Generator | None,
    where: str,
) -> FilePolicy:
    if not deterministic and rng is None:
        raise ValueError("a sampling policy needs rng, for example numpy.random.default_rng(0)")
    try:
        actor, obs_norm = _modules(info, tensors)
    except (TypeError, ValueError, RuntimeError, KeyError) as error:
        problem = str(error).strip().splitlines()[0]
        raise WeightsFileError(f"{where} does not hold the actor its record describes ({problem})") from None
    generator = None if rng is None else torch.Generator().manual_seed(int(rng.integers(2**63)))
    return FilePolicy(actor, obs_norm, info, deterministic, generator)


def _modules(info: PolicyFileInfo, tensors: dict[str, torch.Tensor]) -> tuple[Actor, RunningNorm | None]:
    """The actor (and observation normalisation) the file describes, with its weights loaded."""
    config = SACConfig(
        hidden=info.hidden,
        n_hidden_layers=info.n_hidden_layers,
        log_std_min=info.log_std_min,
        log_std_max=info.log_std_max,
        actor_norm=info.actor_norm,  # type: ignore[arg-type]  # SACConfig refuses an unknown one
        log_std_bound=info.log_std_bound,  # type: ignore[arg-type]  # as it does an unknown bound
    )
    actor = Actor(info.obs_dim, info.act_dim, config, torch.Generator().manual_seed(0))
    actor.load_state_dict({name: t for name, t in tensors.items() if name.startswith("net.")})
    for layer in actor.modules():
        if isinstance(layer, StackedBatchRenorm):
            layer.eps = info.actor_norm_eps  # the file's, as its `model` text says
    if not info.obs_norm:
        return actor, None
    obs_norm = RunningNorm(info.obs_dim, eps=info.obs_norm_eps)
    obs_norm.mean.copy_(tensors["obs_norm.mean"])
    obs_norm.var.copy_(tensors["obs_norm.var"])
    if not (torch.isfinite(obs_norm.mean).all() and torch.isfinite(obs_norm.var).all()):
        raise ValueError("obs_norm.mean and obs_norm.var must be finite")
    return actor, obs_norm


def policy_from_run(run: TrainedRun) -> tuple[dict[str, torch.Tensor], PolicyFileInfo]:
    """A run's latest actor as a policy file's tensors and info.

    Raises:
        TrainedRunError: The run's agent is not a SAC actor (PrefPPO runs).
    """
    agent = run.agent
    if run.config.algo != "sac" or "actor" not in agent:
        raise TrainedRunError(
            f"run {run.run_id!r} was trained with --algo {run.config.algo}: policy export covers SAC runs"
        )
    actor = agent["actor"]
    sac = run.config.sac
    weights = "net.layers.weights." if sac.actor_norm == "batch-renorm" else "net.weights."
    layers = sum(name.startswith(weights) for name in actor)
    _, obs_dim, hidden = actor[f"{weights}0"].shape
    act_dim = int(actor[f"{weights}{layers - 1}"].shape[-1]) // 2
    norm = agent.get("obs_norm")
    info = PolicyFileInfo(
        obs_dim=int(obs_dim),
        act_dim=act_dim,
        hidden=int(hidden),
        n_hidden_layers=layers - 1,
        log_std_min=sac.log_std_min,
        log_std_max=sac.log_std_max,
        obs_norm=norm is not None,
        obs_norm_eps=RunningNorm(1).eps,
        actor_norm=sac.actor_norm,
        actor_norm_eps=StackedBatchRenorm(1, 1).eps,
        log_std_bound=sac.log_std_bound,
        task=run.config.task,
        goals=run.config.goals,
        max_episode_steps=run.config.max_episode_steps,
        run_id=run.run_id,
        env_step=run.env_step,
        last_success=_number(run.progress.get("last_success")),
        created_at=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    )
    tensors = dict(actor)
    if norm is not None:
        tensors.update({"obs_norm.mean": norm["mean"], "obs_norm.var": norm["var"]})
    return tensors, info


def _number(value: Any) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def save_policy(path: Path, tensors: dict[str, torch.Tensor], info: PolicyFileInfo) -> None:
    """Write a policy file.

    Raises:
        WeightsFileError: `path` does not end in `.safetensors`.
        OSError: It cannot be written.
    """
    check_suffix(Path(path), "policy")
    record = {
        "format": POLICY_FORMAT,
        "format_version": _format_version(info),
        **dataclasses.asdict(info),
        "model": model_description(info.actor_norm, info.log_std_bound),
    }
    save_weights(Path(path), tensors, record)


def export_policy(run_dir: Path, out: Path) -> PolicyFileInfo:
    """Write the latest actor of the SAC run in `run_dir` as a policy file; returns its info.

    Raises:
        StoreError: The run's store cannot be read.
        TrainedRunError: No checkpoint yet, or not a SAC run.
        WeightsFileError: `out` does not end in `.safetensors`.
        OSError: `out` cannot be written.
    """
    check_suffix(Path(out), "policy")
    tensors, info = policy_from_run(read_trained_run(run_dir))
    save_policy(Path(out), tensors, info)
    return info


def export_policy_main(run_dir: Path, out: Path) -> int:
    """`rune export RUN_DIR --policy FILE`: 0 on success, else 1 with a one-line error on stderr."""
    from rune.dataset import run_command

    def export() -> str:
        info = export_policy(run_dir, out)
        return f"wrote the policy of step {info.env_step} to {out}"

    return run_command("export", export, (TrainedRunError, WeightsFileError))
