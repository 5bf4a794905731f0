"""`--preset paper`: each of the paper's RUNE scripts' settings, the nearest-budget rule, given
options kept, and the run's stored record of what it ran with."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import tyro

from app.cli import with_preset
from app.config import SITTING_RUN
from rune.config import TrainConfig
from rune.experiment import ExperimentConfig, cell_config, grid
from rune.presets import PAPER_SCRIPTS, PaperScript, apply_preset, paper_script
from rune.rundir import config_from_record, new_run_record
from rune.sac import SACConfig

SCRIPTS = {
    "door_close/500": (
        "num_train_steps=500000 reward_batch=50 max_feedback=500 num_unsup_steps=9000 num_interact=10000"
    ),
    "door_close/1000": (
        "num_train_steps=500000 reward_batch=50 max_feedback=1000 num_unsup_steps=9000 num_interact=10000"
    ),
    "door_open/2000": (
        "num_train_steps=1000000 reward_batch=50 max_feedback=2000 num_unsup_steps=9000 num_interact=10000"
    ),
    "door_open/4000": (
        "num_train_steps=1000000 reward_batch=50 max_feedback=4000 num_unsup_steps=9000 num_interact=10000"
    ),
    "door_unlock/2500": (
        "num_train_steps=1000000 reward_batch=25 max_feedback=2500 num_unsup_steps=9000 num_interact=10000"
    ),
    "door_unlock/5000": (
        "num_train_steps=1000000 reward_batch=50 max_feedback=5000 num_unsup_steps=9000 num_interact=10000"
    ),
    "drawer_open/5000": (
        "agent.params.beta_decay=0.001 num_train_steps=1000000 reward_batch=100 "
        "max_feedback=5000 num_unsup_steps=9000 num_interact=10000"
    ),
    "drawer_open/10000": (
        "num_train_steps=1000000 reward_batch=100 max_feedback=10000 num_unsup_steps=9000 num_interact=10000"
    ),
    "sweep_into/5000": (
        "num_train_steps=2000000 reward_batch=50 max_feedback=5000 num_unsup_steps=9000 num_interact=10000"
    ),
    "sweep_into/10000": (
        "num_train_steps=2000000 reward_batch=50 max_feedback=10000 num_unsup_steps=9000 num_interact=10000"
    ),
    "window_close/500": (
        "num_train_steps=1000000 reward_batch=10 max_feedback=500 num_unsup_steps=9000 num_interact=10000"
    ),
    "window_close/1000": (
        "num_train_steps=500000 reward_batch=10 max_feedback=1000 num_unsup_steps=9000 num_interact=10000"
    ),
    "button_press/10000": (
        "--total-timesteps 4000000 --re-num-interaction 10000 --unsuper-step "
        "32000 --re-max-feed 10000 --re-batch 100"
    ),
    "button_press/20000": (
        "--total-timesteps 4000000 --re-num-interaction 10000 --unsuper-step "
        "32000 --re-max-feed 20000 --re-batch 100"
    ),
}
"""The settings each RUNE script of rll-research/rune passes, copied from `scripts/TASK/BUDGET/`
(the other flags are the config's defaults or this project's)."""

FLAGS = {
    "num_train_steps": "steps", "--total-timesteps": "steps", "reward_batch": "session_size",
    "--re-batch": "session_size", "num_interact": "session_interval",
    "--re-num-interaction": "session_interval", "num_unsup_steps": "unsup_steps",
    "--unsuper-step": "ppo.unsup_steps", "agent.params.beta_decay": "rho", "max_feedback": "feedback",
    "--re-max-feed": "feedback",
}  # fmt: skip
"""Each script flag, by the run option it stands for."""


def _script_settings(flags: str) -> dict[str, float]:
    pairs = (
        [f.split("=") for f in flags.split()]
        if "=" in flags
        else list(zip(*[iter(flags.split())] * 2, strict=True))
    )
    settings = {FLAGS[flag]: float(value) for flag, value in pairs}
    if "num_train_steps" in flags:
        settings.setdefault("rho", 1e-5)  # config/agent/sac_explore.yaml's beta_decay
    return settings


def _value(config: TrainConfig, name: str) -> object:
    section, _, field = name.rpartition(".")
    return getattr(getattr(config, section) if section else config, field)


def test_every_script_has_one_row_and_every_row_a_script() -> None:
    assert sorted(row.script for row in PAPER_SCRIPTS) == sorted(
        f"scripts/{key}/run_{'PrefPPO' if 'button' in key else 'PEBBLE'}_rune.sh" for key in SCRIPTS
    )


@pytest.mark.parametrize("row", PAPER_SCRIPTS, ids=lambda row: row.script)
def test_the_paper_preset_reproduces_each_script(row: PaperScript) -> None:
    expected = _script_settings(SCRIPTS[row.script.split("/", 1)[1].rsplit("/", 1)[0]])
    given = TrainConfig(task=row.task, algo=row.algo, feedback=int(expected["feedback"]), preset="paper")
    config, notes = apply_preset(given)
    assert notes == []
    assert config.schedule == "sessions"
    for name, value in expected.items():
        assert _value(config, name) == pytest.approx(value), name
    if row.algo == "ppo":  # the PrefPPO script sets no bonus: the run keeps B-Pref's
        assert config.ppo.rho == TrainConfig().ppo.rho


def test_a_budget_between_scripts_takes_the_nearest_one() -> None:
    assert paper_script("door-close-v3", "sac", 200) == paper_script("door-close-v3", "sac", 500)
    assert paper_script("window-close-v3", "sac", 700).feedback == 500  # type: ignore[union-attr]
    assert paper_script("drawer-open-v3", "sac", 7500).feedback == 5000  # type: ignore[union-attr]
    config, _ = apply_preset(TrainConfig(task="drawer-open-v3", feedback=3000, preset="paper"))
    assert (config.feedback, config.steps, config.session_size, config.rho) == (3000, 1_000_000, 100, 1e-3)


def test_options_given_keep_their_value_and_say_where_they_differ() -> None:
    given = TrainConfig(task="drawer-open-v3", feedback=5000, steps=20_000, preset="paper")
    config, notes = apply_preset(given)
    assert config.steps == 20_000 and config.session_size == 100
    assert notes == [
        "--preset paper: --steps 20000 as given; scripts/drawer_open/5000/run_PEBBLE_rune.sh sets 1000000"
    ]


def test_a_task_the_paper_did_not_run_keeps_the_defaults_and_says_so() -> None:
    config, notes = apply_preset(TrainConfig(task="reach-v3", preset="paper"))
    assert dataclasses.replace(config, preset="none") == TrainConfig(task="reach-v3")
    assert len(notes) == 1 and "the paper ran no reach-v3 with --algo sac" in notes[0]
    assert "drawer-open-v3 (--algo sac)" in notes[0]
    assert apply_preset(TrainConfig(task="drawer-open-v3"))[0] == TrainConfig(task="drawer-open-v3")


def test_the_command_line_takes_the_preset_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--task", "window-close-v3", "--feedback", "1000", "--preset", "paper", "--rho", "0.001"]
    config = with_preset(tyro.cli(TrainConfig, args=args), TrainConfig())
    assert (config.steps, config.session_size, config.rho) == (500_000, 10, 0.001)
    assert "--rho 0.001 as given" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tyro.cli(TrainConfig, args=["--preset", "papers"])
    # `rune serve`'s own run is what an option is compared with there: the preset gives the
    # paper's schedule and length instead of the sitting's.
    served = with_preset(dataclasses.replace(SITTING_RUN, preset="paper"), SITTING_RUN)
    assert (served.schedule, served.steps, served.unsup_steps, served.feedback) == (
        "sessions",
        500_000,
        9000,
        200,
    )
    # A resumed run keeps what it stored.
    resumed = dataclasses.replace(TrainConfig(task="drawer-open-v3", preset="paper"), resume=True)
    assert with_preset(resumed, TrainConfig()) == resumed


def test_an_experiment_applies_the_preset_to_every_cell(tmp_path: Path) -> None:
    base = TrainConfig(preset="paper", eval_every=1000)
    config = ExperimentConfig(
        out=tmp_path,
        tasks=("door-close-v3", "drawer-open-v3"),
        methods=("rune",),
        feedback=(500, 10_000),
        base=base,
    )
    settings = {
        (run.task, run.feedback): (run.steps, run.session_size, run.rho)
        for run in (cell_config(config, cell, resume=False) for cell in grid(config))
    }
    assert settings == {
        ("door-close-v3", 500): (500_000, 50, 1e-5),
        ("door-close-v3", 10_000): (500_000, 50, 1e-5),
        ("drawer-open-v3", 500): (1_000_000, 100, 1e-3),
        ("drawer-open-v3", 10_000): (1_000_000, 100, 1e-5),
    }


def test_a_run_records_its_preset_and_what_it_ran_on() -> None:
    record = new_run_record(apply_preset(TrainConfig(task="drawer-open-v3", preset="paper"))[0])
    assert record["preset"] == "paper" and record["steps"] == 1_000_000
    assert record["versions"]["metaworld"] == "3.1.1" and record["versions"]["mujoco"] == "3.3.0"
    assert {"torch", "numpy", "rune-hitl"} <= set(record["versions"])
    assert config_from_record(record).preset == "paper"  # the extra key is ignored on reading


CROSSQ_STUDY_OPTIONS = [
    "--sac.critic", "crossq", "--sac.batch-size", "256", "--sac.critic-lr", "1e-3",
    "--sac.actor-lr", "1e-3", "--sac.adam-betas", "0.5", "0.999", "--sac.policy-delay", "3",
]  # fmt: skip
"""The crossq arm of the learner study (experiments/learners/README.md), option by option."""


def test_the_crossq_learner_is_the_studys_crossq_arm_by_one_name(capsys: pytest.CaptureFixture[str]) -> None:
    named = with_preset(tyro.cli(TrainConfig, args=["--learner", "crossq"]), TrainConfig())
    spelled = tyro.cli(TrainConfig, args=CROSSQ_STUDY_OPTIONS)
    assert named.sac == spelled.sac and named.learner == "crossq"
    assert capsys.readouterr().err == ""
    # The paper's learner changes nothing; an option given keeps its value and says so.
    assert apply_preset(TrainConfig())[0] == TrainConfig()
    larger = with_preset(
        tyro.cli(TrainConfig, args=["--learner", "crossq", "--sac.batch-size", "512"]), TrainConfig()
    )
    assert (larger.sac.batch_size, larger.sac.critic, larger.sac.policy_delay) == (512, "crossq", 3)
    assert "--learner crossq: --sac.batch-size 512 as given" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tyro.cli(TrainConfig, args=["--learner", "crossx"])


CROSSQ_SB3_STUDY_OPTIONS = [
    "--learner", "crossq", "--sac.actor-norm", "batch-renorm", "--sac.init-temperature", "1",
    "--sac.alpha-lr", "1e-3", "--sac.log-std-bound", "clip", "--sac.log-std-min", "-20",
    "--sac.alpha-loss", "log-alpha", "--sac.alpha-betas", "0.9", "0.999", "--sac.init", "linear",
]  # fmt: skip
"""The crossq-sb3 arm of the learner study's follow-up (experiments/learners/README.md), as run."""


def test_the_crossq_sb3_learner_is_the_followups_arm_by_one_name(capsys: pytest.CaptureFixture[str]) -> None:
    named = with_preset(tyro.cli(TrainConfig, args=["--learner", "crossq-sb3"]), TrainConfig())
    spelled = with_preset(tyro.cli(TrainConfig, args=CROSSQ_SB3_STUDY_OPTIONS), TrainConfig())
    assert named.sac == spelled.sac and named.learner == "crossq-sb3"
    assert capsys.readouterr().err == ""
    # Beyond `crossq`'s settings, it sets sb3-contrib's actor and temperature, and nothing else.
    crossq = with_preset(TrainConfig(learner="crossq"), TrainConfig()).sac
    fields = [f.name for f in dataclasses.fields(crossq)]
    differ = {name for name in fields if getattr(crossq, name) != getattr(named.sac, name)}
    assert differ == {
        "actor_norm", "init_temperature", "alpha_lr", "alpha_betas", "alpha_loss", "log_std_bound",
        "log_std_min", "init",
    }  # fmt: skip


def test_a_grid_and_a_resumed_run_keep_the_learner_as_stored(tmp_path: Path) -> None:
    config = ExperimentConfig(
        out=tmp_path,
        tasks=("door-close-v3",),
        methods=("task-reward",),
        seeds=(0,),
        base=TrainConfig(learner="crossq"),
    )
    (cell,) = grid(config)
    assert cell_config(config, cell, resume=False).sac == apply_preset(TrainConfig(learner="crossq"))[0].sac
    stored = config_from_record(new_run_record(apply_preset(TrainConfig(learner="crossq"))[0]))
    assert stored.learner == "crossq" and stored.sac.critic == "crossq"
    resumed = dataclasses.replace(stored, resume=True)
    assert with_preset(resumed, TrainConfig()) == resumed


def test_sb3s_learner_options_survive_the_run_record() -> None:
    sac = SACConfig(
        critic="crossq", log_std_bound="clip", log_std_min=-20.0, alpha_loss="log-alpha",
        alpha_betas=(0.9, 0.999), init="linear",
    )  # fmt: skip
    config = TrainConfig(sac=sac)
    assert config_from_record(json.loads(json.dumps(new_run_record(config)))).sac == sac
