"""A tab's side panel: what the learning is doing (Progress) and what to do about it (Run)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import viser
import viser.uplot

from app.clips import EvalClip, eval_clip_html
from app.labellers import LabellersView
from app.messages import ProblemLog, counted, plain
from app.runs import METHODS, ActiveRun, FormError, FormFamily, family_title, form_families, new_run_config
from app.stats import Curve, RunSnapshot, pace_text, percent
from app.trainer_process import TrainerStatus
from rune.config import TrainConfig
from rune.store import StoreError


class RunControls(Protocol):
    """What the Run tab asks of the app (`app.server.App` is it; the panel does not import it, as
    the server builds the panels)."""

    problems: ProblemLog
    """Where a failure the page cannot fix is reported."""

    @property
    def active(self) -> ActiveRun:
        """The run the app serves now."""
        ...

    def set_paused(self, paused: bool) -> None:
        """Pause or continue the trainer."""
        ...

    def resume_training(self) -> None:
        """Restart a dead trainer from the run's last checkpoint."""
        ...

    def start_new_run(self, config: TrainConfig) -> None:
        """Serve a new run with `config`."""
        ...

    def export(self, client: viser.ClientHandle, suffix: str, report: Callable[[str], None]) -> None:
        """Send the run's labels to `client` as a `suffix` file; `report` says how it went."""
        ...


PLOT_HEIGHT = 240
"""The height of a curve in the side panel, in pixels, however narrow the panel: its y axis's label,
with the unit, needs it (a width-to-height ratio would cut it in a 1024 px window)."""

AXIS_FONT, AXIS_LABEL_SIZE = "12px system-ui, sans-serif", 20
"""The axes' labels in the size of their values, in a band `AXIS_LABEL_SIZE` px deep (uPlot's
default is 14 px bold in 30 px, which the long labels with units cannot fit)."""

PLOT_PADDING = (16, 28, 4, 4)
"""Pixels around a plot (top, right, bottom, left): room for the y axis's top value and the x
axis's last, which uPlot's default cuts in half."""

ROBOT_WIDTH = 240
"""The widest the Progress tab shows the robot's latest evaluation episode, in pixels: across the
side panel, the square clip would push the curves below a 1280x800 window."""

STEP_AXIS = "environment steps"
"""The x axis of every curve: the run's progress, in the unit its budget and schedule are counted in."""

SECOND_SERIES_DASH = (6.0, 4.0)
"""A plot's second series is dashed (dash, gap in pixels): told from the first by its line, not
only by its colour."""


def _plot(
    gui: viser.GuiApi,
    title: str,
    axis: str,
    label: str,
    color: str,
    y_range: tuple[float, float] | None,
    more: tuple[tuple[str, str], ...] = (),
    aspect: float | None = None,
    visible: bool = True,
) -> viser.GuiUplotHandle:
    """A plot of one series against env steps, its y axis labelled `axis` (with the unit), and of
    each (label, colour) in `more` beside it, dashed; `PLOT_HEIGHT` tall, or `aspect` times as wide
    as tall."""
    y_scale: viser.uplot.Scale = {"auto": True} if y_range is None else {"range": y_range}
    lines = [viser.uplot.Series(label=label, stroke=color, width=2)]
    lines += [
        viser.uplot.Series(label=name, stroke=stroke, width=2, dash=SECOND_SERIES_DASH)
        for name, stroke in more
    ]
    # uPlot draws nothing after an update if it was created without points: start with a gap.
    return gui.add_uplot(
        (np.zeros(1), *[np.full(1, np.nan)] * len(lines)),
        (viser.uplot.Series(label="environment step"), *lines),
        title=title,
        scales={"x": {"time": False}, "y": y_scale},
        axes=(
            viser.uplot.Axis(label=STEP_AXIS, labelFont=AXIS_FONT, labelSize=AXIS_LABEL_SIZE),
            viser.uplot.Axis(label=axis, labelFont=AXIS_FONT, labelSize=AXIS_LABEL_SIZE),
        ),
        aspect=aspect or 1.0,
        height=None if aspect else PLOT_HEIGHT,
        padding=PLOT_PADDING,
        visible=visible,
    )


def success_plot(
    gui: viser.GuiApi, aspect: float | None = None, visible: bool = True
) -> viser.GuiUplotHandle:
    """The evaluation success rate against env steps, in percent: the Progress tab's first curve,
    and the labelling area's once no more labels are asked."""
    return _plot(
        gui, "Success rate (evaluation)", "episodes solved (%)", "success", "#2f9e44", (0.0, 100.0),
        aspect=aspect, visible=visible,
    )  # fmt: skip


def success_data(curve: Curve) -> tuple[np.ndarray, np.ndarray]:
    """`success_plot`'s data: env steps and the success rate in percent."""
    return curve.steps, 100.0 * curve.values


def trainer_text(phase: str | None, status: str) -> str:
    """What the trainer does: its phase while it runs (`learning (running)`), else the run's end."""
    if status in ("finished", "failed"):
        return plain(status)
    return f"{plain(phase or 'starting')} ({plain(status)})"


def summary_text(snapshot: RunSnapshot, annotator: str | None, labelled: int) -> str:
    """The progress summary as markdown; agreement only for an annotator who has answered."""
    if not snapshot.exists:
        return "**Trainer:** starting the run…"
    lines = [
        f"**Trainer:** {trainer_text(snapshot.phase, snapshot.status)}",
        f"**Environment steps:** {snapshot.env_step:,} / {snapshot.total_steps:,}",
        f"**Labels:** {snapshot.labels_used} / {snapshot.budget} in the run",
    ]
    schedule = snapshot.schedule
    if schedule is not None and schedule.continuous:
        lines.append(
            f"**Queue:** {counted(snapshot.session_waiting, 'pair')} ready; labels paced over the run, "
            f"{pace_text(schedule, snapshot.env_step)}"
        )
        if snapshot.phase == "waiting for labels" and snapshot.status == "running":
            behind = schedule.behind(snapshot.env_step, snapshot.labels_used)
            lines.append(
                f"**Training holds** for the labels to catch up with the pace ({counted(behind, 'label')} "
                "behind): it goes on as they come"
            )
    elif snapshot.session is not None:
        lines.append(
            f"**Feedback session {snapshot.session}:** {snapshot.session_answered} answered, "
            f"{snapshot.session_waiting} waiting"
        )
    if annotator is not None:
        you = f"**{plain(annotator)}:** {counted(labelled, 'label')} in this tab"
        agreement = snapshot.agreement.get(annotator)
        if labelled and agreement is not None and agreement.rate is not None:
            rate, decided = percent(agreement.rate), agreement.decided
            you += f"; agrees with the true reward on {rate} of {decided} clear choices"
        lines.append(you)
    if len(snapshot.reward_accuracy):
        accuracy = f"**Reward model accuracy:** {percent(snapshot.reward_accuracy.last)} on the labels"
        if len(snapshot.reward_prequential):
            unseen = percent(snapshot.reward_prequential.last)
            accuracy += f" it trained on; {unseen} on the newest ones, before it saw them"
        lines.append(accuracy)
    if len(snapshot.success):
        lines.append(f"**Success rate:** {percent(snapshot.success.last)} at the last evaluation")
    elif len(snapshot.returns):  # a task without a success flag
        lines.append(f"**Return:** {snapshot.returns.last:.1f} at the last evaluation")
    return "  \n".join(lines)


ENDED = {"finished": "The run has finished", "paused": "The operator has paused the run"}
"""Run statuses at which the Progress tab says what the labels did, and how it says the run stopped."""

SPENT = "The run got the last label of its budget"
"""How the summary says a run that trains on has all its labels (it says what they did, too)."""

LAST_EVALUATIONS = 3
"""Evaluations the end-of-run summary averages (the results protocol's)."""


def outcome_text(snapshot: RunSnapshot, labelled: int) -> str:
    """What the labels did, once the run has ended, been paused or spent its label budget; "" while
    it trains and asks for labels. The labelling area shows it too, when no more labels are asked."""
    ended = ENDED.get(snapshot.status) or (SPENT if snapshot.budget_spent else None)
    if not snapshot.exists or ended is None:
        return ""
    yours = f" ({labelled} from this tab)" if labelled else ""
    lines = [
        "### What your labels did",
        f"{ended} at environment step {snapshot.env_step:,} of {snapshot.total_steps:,}, with "
        f"{snapshot.labels_used} labels in all{yours}.",
    ]
    success = snapshot.success
    if len(success):
        last = success.values[-LAST_EVALUATIONS:]
        each = ", ".join(percent(float(v)) for v in last)
        lines.append(
            f"At its last {len(last)} evaluations the robot succeeded in {each} of its episodes "
            f"(mean {percent(float(last.mean()))}); at the first, {percent(float(success.values[0]))}. "
            "The success curve shows the way there, and the clip what it does now."
        )
    elif len(snapshot.returns):  # a task without a success flag: its return says how it went
        last = snapshot.returns.values[-LAST_EVALUATIONS:]
        each = ", ".join(f"{float(v):.1f}" for v in last)
        lines.append(
            f"At its last {len(last)} evaluations the robot's mean return was {each} "
            f"(mean {float(last.mean()):.1f}); at the first, {float(snapshot.returns.values[0]):.1f}. "
            "The return curve shows the way there, and the clip what it does now."
        )
    else:
        lines.append("No evaluation has run yet, so there is no success rate to show.")
    return "\n\n".join(lines)


class ProgressView:
    """The Progress tab: summary, label budget, and the learning curves."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self._outcome = gui.add_markdown("", visible=False)
        self._summary = gui.add_markdown("")
        self._budget = gui.add_progress_bar(0.0, color="teal")
        self._next = gui.add_markdown("")
        self._robot_title = gui.add_markdown("**What the robot does now**", visible=False)
        self._robot = gui.add_html("", visible=False)
        self._robot_shown: int | None = None
        self._plots = {
            "success": success_plot(gui),
            "returns": _plot(gui, "Return (evaluation)", "return per episode", "return", "#1971c2", None),
            "reward_accuracy": _plot(
                gui,
                "Reward model accuracy",
                "labels predicted (%)",
                "trained on",
                "#e8590c",
                (0.0, 100.0),
                (("unseen", "#6741d9"),),
            ),
        }
        self._lengths = dict.fromkeys(self._plots, 0)

    @property
    def plots(self) -> tuple[viser.GuiUplotHandle, ...]:
        """The learning curves, in the order shown."""
        return tuple(self._plots.values())

    def render(
        self, snapshot: RunSnapshot, annotator: str | None, labelled: int, robot: EvalClip | None = None
    ) -> None:
        """Show `snapshot` and the latest evaluation episode; plots and the clip are sent again
        only when they change."""
        if robot is not None and robot.segment_id != self._robot_shown:
            self._robot_shown = robot.segment_id
            self._robot.content = (
                f'<div style="max-width:{ROBOT_WIDTH}px;margin:0 auto">{eval_clip_html(robot)}</div>'
            )
            self._robot_title.visible = self._robot.visible = True
        outcome = outcome_text(snapshot, labelled)
        if outcome != self._outcome.content:
            self._outcome.content = outcome
            self._outcome.visible = bool(outcome)
        self._summary.content = summary_text(snapshot, annotator, labelled)
        budget = 100.0 * snapshot.labels_used / snapshot.budget if snapshot.budget else 0.0
        self._budget.value = budget  # type: ignore[misc]  # viser's setter is typed wider than its getter
        upcoming = snapshot.next_pairs if snapshot.exists and not snapshot.session_waiting else ""
        self._next.content = f"*{upcoming}*" if upcoming else ""
        for name, plot in self._plots.items():
            curve: Curve = getattr(snapshot, name)
            if len(curve) and len(curve) != self._lengths[name]:
                self._lengths[name] = len(curve)
                if name == "reward_accuracy":  # with the accuracy on labels not yet trained on
                    unseen = snapshot.reward_prequential.at(curve.steps)
                    plot.data = (curve.steps, 100.0 * curve.values, 100.0 * unseen)
                elif name == "success":
                    plot.data = success_data(curve)
                else:
                    plot.data = (curve.steps, curve.values)


class ControlsView:
    """The Run tab: the trainer's state, pause and resume, downloads, the labellers, and a new run."""

    def __init__(self, client: viser.ClientHandle, app: RunControls) -> None:
        self.client, self.app = client, app
        gui = client.gui
        self._trainer = gui.add_markdown("")
        self._resume = gui.add_button("Resume training", color="red", visible=False)
        self._resume.on_click(lambda _: self._on_resume())
        self._pause = gui.add_button("Pause training", color="yellow")
        self._pause.on_click(lambda _: self._on_pause(True))
        self._continue = gui.add_button("Continue training", color="green", visible=False)
        self._continue.on_click(lambda _: self._on_pause(False))
        self._message = gui.add_markdown("")
        with gui.add_folder("Download the labels"):
            for suffix in (".parquet", ".npz", ".jsonl"):
                button = gui.add_button(f"Download {suffix[1:].upper()}", icon=viser.Icon.DOWNLOAD)
                button.on_click(self._download_handler(suffix))
        self._labellers = LabellersView(gui, lambda: (app.active.store, app.active.run_id), app.problems)
        self._build_new_run_form(gui)

    def _build_new_run_form(self, gui: viser.GuiApi) -> None:
        base = self.app.active.config
        families = {family.title: family for family in form_families()}
        with gui.add_folder("New run", expand_by_default=False):
            title = family_title(base.task)
            self._family = gui.add_dropdown("Task family", tuple(families), initial_value=title)
            self._task = gui.add_text("Task", base.task, hint="A task name, with its family's prefix")
            self._names = gui.add_markdown(f"*{families[title].names}*")
            self._family.on_update(lambda _: self._on_family(families[self._family.value]))
            self._method = gui.add_dropdown("Method", METHODS, initial_value=base.method)
            self._feedback = gui.add_number("Label budget", base.feedback, min=1, step=1)
            self._beta0 = gui.add_number("beta0", base.beta0, min=0.0, step=0.001)
            self._rho = gui.add_number("rho", base.rho, min=0.0, max=0.999999, step=1e-6)
            gui.add_button("Start new run", color="green").on_click(lambda _: self._on_new_run())
            self._form_message = gui.add_markdown("")

    # Callbacks.

    def _on_pause(self, paused: bool) -> None:
        try:
            self.app.set_paused(paused)
        except StoreError as error:
            self._message.content = f"**Cannot {'pause' if paused else 'continue'}:** {plain(error)}"
            self.app.problems.report(str(error))
            return
        self._pause.visible, self._continue.visible = not paused, paused
        self._message.content = "Paused: the trainer holds at its next check." if paused else ""

    def _on_resume(self) -> None:
        try:
            self.app.resume_training()
        except FormError as error:
            self._message.content = f"**Cannot resume:** {plain(error)}"
            return
        self._resume.visible = False
        self._message.content = "Resuming from the last checkpoint…"

    def _on_family(self, family: FormFamily) -> None:
        self._task.value = family.example  # type: ignore[misc]  # viser's setter is typed wider
        self._names.content = f"*{family.names}*"

    def _download_handler(self, suffix: str) -> Callable[[Any], None]:
        return lambda _: self._on_download(suffix)

    def _on_download(self, suffix: str) -> None:
        self._message.content = f"Preparing the {suffix[1:].upper()} file…"
        self.app.export(self.client, suffix, self._report)

    def _report(self, message: str) -> None:
        self._message.content = message

    def _on_new_run(self) -> None:
        try:
            config = new_run_config(
                self.app.active.config,
                self._task.value,
                self._method.value,
                self._feedback.value,
                self._beta0.value,
                self._rho.value,
            )
            self.app.start_new_run(config)
        except FormError as error:
            self._form_message.content = f"**Not started:** {plain(error)}"
            return
        self._form_message.content = f"Starting **{plain(config.resolved_run_dir().name)}**…"

    # The monitor's tick.

    def render(self, snapshot: RunSnapshot, trainer: TrainerStatus) -> None:
        """Show the trainer's state and offer what fits it (viser sends only what changed)."""
        self._trainer.content = f"**Run:** {plain(snapshot.run_id)}  \n{trainer.text}"
        self._resume.visible = trainer.can_resume
        paused = snapshot.status == "paused"
        running = snapshot.exists and snapshot.status in ("created", "running", "paused") and trainer.alive
        self._pause.visible = running and not paused
        self._continue.visible = running and paused
        self._labellers.render(snapshot.labellers)
