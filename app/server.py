"""`rune serve`: the labelling web app, with its trainer process and its clip renderer.

`App` is the whole application and can be started and stopped inside a test:

- the viser server behind the access checks of `app.access` (a labeller and an operator token
  per launch), one `Tab` per browser tab, built in `on_client_connect`; only the operator's tabs
  get the Run tab (pause, downloads, new runs, resume);
- the run it serves (`ActiveRun`: configuration and store), whose lock it holds from before
  anything of the run starts (`claim_run`), and the trainer process training it, started through a
  `TrainerLauncher` and handed the lock (None: the app trains nothing, e.g. in tests);
- three threads besides viser's: the clip worker (renders pairs ahead), the monitor (reads a
  snapshot of the run twice a second, watches the trainer process, refreshes every tab) and a
  one-thread job queue for what a button asks but takes long (a new run, resume, an export).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import secrets
import signal
import sys
import tempfile
import threading
import webbrowser
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import viser

from app.access import (
    AccessTokens,
    Gate,
    QuietHandshakes,
    Role,
    base_url,
    claim_tab,
    exposure_warning,
    start_viser,
)
from app.clips import ClipWorker, EvalClip
from app.config import ServeConfig
from app.labelling import LabellingView
from app.messages import ProblemLog, plain
from app.page import fit_page
from app.panels import ControlsView, ProgressView
from app.runs import ActiveRun, FormError, check_config
from app.session import LabellingSession
from app.stats import RunSnapshot, SnapshotReader
from app.trainer_process import (
    SpawnedTrainer,
    TrainerHandle,
    TrainerLauncher,
    TrainerStatus,
    config_from_stored,
    describe_exit,
)
from rune.config import TrainConfig
from rune.render import select_backend
from rune.rundir import LOCK, RunDir, RunLock, RunLockedError
from rune.store import Store, StoreError, store_path

log = logging.getLogger(__name__)

TICK_SECONDS = 0.5
"""How often the monitor reads the run and refreshes the tabs."""

MAIN_WIDTH, SIDE_WIDTH = 860, 330
"""Pixel widths viser gives the labelling panel (docked left) and the progress panel (docked right)
until the page's stylesheet (`app.page`) fits them to the window."""

TAB_HOLDER = "tab-"
"""How every tab's lease holder id starts (then its client id and a random part)."""


@dataclasses.dataclass(frozen=True)
class Tab:
    """One browser tab: its lease holder id, its role and its views."""

    holder: str
    """The tab's lease holder id in the store."""
    role: Role
    """What its token lets it do."""
    labelling: LabellingView
    """The labelling view (main panel)."""
    progress: ProgressView
    """The Progress tab of the side panel."""
    controls: ControlsView | None
    """The Run tab of the side panel; None in a labeller's tab, which has no Run tab at all."""
    refreshing: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False, compare=False)
    """Held while the views are brought up to date: a new tab's first refresh and the monitor's
    may come at once, and a viser folder takes one `with` block at a time."""

    def refresh(self, snapshot: RunSnapshot, trainer: TrainerStatus, robot: EvalClip | None = None) -> None:
        """Bring every view up to date (`robot`: the latest evaluation episode, rendered)."""
        with self.refreshing:
            self.labelling.refresh(snapshot, robot)
            self.progress.render(snapshot, self.labelling.annotator, self.labelling.labelled, robot)
            if self.controls is not None:
                self.controls.render(snapshot, trainer)


class App:
    """The labelling app: viser server, per-tab views, clip worker, trainer process, monitor."""

    def __init__(
        self,
        config: ServeConfig,
        launcher: TrainerLauncher | None = SpawnedTrainer,
        lock: RunLock | None = None,
    ) -> None:
        """Prepare the app for `config` (its `train.run_dir` set); `start` starts it.

        `lock` is the run's lock when the caller took it already (`serve_main` does, before it
        reads the store); otherwise `start` takes it. The app gives it back in `stop`.
        """
        self.config = config
        self._launcher = launcher
        self._run_lock = lock
        self.tokens = AccessTokens.generate()
        """This launch's labeller and operator tokens."""
        self.problems = ProblemLog(log)
        """Store faults and the like, printed once each however often the threads meet them."""
        self.clips = ClipWorker(
            config.clip_width,
            config.clip_height,
            config.prerender,
            self._clip_ready,
            threads=config.render_threads,
            problems=self.problems,
            on_fatal=self.fail,
        )
        self.server: viser.ViserServer | None = None
        self.snapshot = RunSnapshot(config.train.resolved_run_dir().name, exists=False)
        """The run as the monitor last read it."""
        self._tabs: dict[int, Tab] = {}
        self._roles: dict[int, Role] = {}
        self._quiet = QuietHandshakes()
        self._stores: list[Store] = []
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self._read_now = threading.Event()  # a label was saved: read the run without waiting a tick
        self._jobs = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rune-jobs")
        self._monitor = threading.Thread(target=self._monitor_loop, name="rune-monitor", daemon=True)
        self._trainer: TrainerHandle | None = None
        self._exit_seen = False
        self._busy: str | None = None
        self._problem: str | None = None
        self.failure: str | None = None
        """Why the app stopped by itself (a part of it cannot go on), or None."""

    # Life cycle.

    def start(self) -> None:
        """Take the run's lock, open its store, start the trainer, clip worker, monitor and server.

        Raises:
            FormError: The run directory is a file or cannot be made.
            RunLockedError: Another live process trains the run.
        """
        if self._run_lock is None:
            self._run_lock = claim_run(self.config.train.resolved_run_dir())
        self._open(self.config.train)
        self._start_trainer(self.config.train)
        logging.getLogger("websockets.server").addFilter(self._quiet)
        self.server = start_viser(self.config.host, self.config.port, Gate(self.tokens, self.config.host))
        self.server.gui.set_panel_label("RUNE labelling")
        self.server.on_client_connect(self._note_role)  # async: runs, in order, before _connect
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self.clips.start()
        self._monitor.start()

    @property
    def url(self) -> str:
        """The labellers' address, with their token."""
        return f"{self._base_url()}?token={self.tokens.labeller}"

    @property
    def operator_url(self) -> str:
        """The operator's address, with the operator token: labelling and the Run tab."""
        return f"{self._base_url()}?token={self.tokens.operator}"

    def _base_url(self) -> str:
        assert self.server is not None, "start the app first"
        return base_url(self.server.get_host(), self.server.get_port())

    def wait(self) -> None:
        """Block until `stop` or `fail` (or Ctrl-C, as KeyboardInterrupt)."""
        while not self._stopping.wait(1.0):
            pass

    def fail(self, reason: str) -> None:
        """Stop the app because a part of it cannot go on (said in one line where it happened):
        `wait` returns and `failure` says why."""
        self.failure = reason
        self._stopping.set()
        self._read_now.set()

    def stop(self) -> None:
        """Return every tab's lease, stop the threads, the trainer and the server, close the stores."""
        self._stopping.set()
        self._read_now.set()
        if self._monitor.is_alive():
            self._monitor.join()
        self.clips.stop()
        self._jobs.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            tabs, self._tabs = list(self._tabs.values()), {}
        for tab in tabs:
            tab.labelling.close()
        if self.server is not None:
            self.server.stop()
        logging.getLogger("websockets.server").removeFilter(self._quiet)
        if self._trainer is not None:
            self._trainer.stop()  # the monitor has stopped: this exit is not recorded as a death
        for store in self._stores:
            store.close()
        if self._run_lock is not None:  # last: nobody else may train the run before its trainer is gone
            self._run_lock.release()

    # The run and its trainer.

    @property
    def active(self) -> ActiveRun:
        """The run the app serves now."""
        return self._active

    def _open(self, config: TrainConfig) -> None:
        store = Store.open(config.resolved_run_dir())
        # A server that was killed left its tabs' leases behind; none of those tabs can answer now.
        store.release_holders(TAB_HOLDER)
        run = ActiveRun(config, store)
        with self._lock:
            self._stores.append(store)
            self._active, self._reader = run, SnapshotReader(store, run.run_id)
        self.clips.follow(run if run.human else None)

    def _start_trainer(self, config: TrainConfig) -> None:
        if self._launcher is None:
            return
        trainer = self._launcher(config, self._run_lock)
        with self._lock:
            self._trainer, self._exit_seen, self._problem = trainer, False, None

    def trainer_status(self) -> TrainerStatus:
        """The trainer process's state, for the Run panel."""
        with self._lock:
            trainer, busy, problem = self._trainer, self._busy, self._problem
        if busy is not None:
            return TrainerStatus(busy, alive=True, can_resume=False)
        if problem is not None:  # the previous run's trainer was stopped: offer to resume it
            return TrainerStatus(problem, alive=False, can_resume=True)
        if self._launcher is None or trainer is None:
            return TrainerStatus("The trainer runs outside this app.", alive=True, can_resume=False)
        code = trainer.exitcode
        if code is None:
            return TrainerStatus("**Trainer process:** running.", alive=True, can_resume=False)
        if code == 0:
            return TrainerStatus("**Trainer process:** finished.", alive=False, can_resume=False)
        error = trainer.error or self.snapshot.last_error or "no error was recorded"
        stopped = f"**The trainer process stopped:** it {describe_exit(code)}."
        text = f"{stopped}  \n{plain(error)}  \nNo label is lost."
        return TrainerStatus(text, alive=False, can_resume=True)

    def set_paused(self, paused: bool) -> None:
        """Ask the trainer to hold (it checks every few dozen steps), or to go on."""
        self.active.store.set_run_status(self.active.run_id, "paused" if paused else "running")

    def resume_training(self) -> None:
        """Restart a dead trainer from the run's last checkpoint (in the job thread).

        Raises:
            FormError: The trainer still runs, or the run has no checkpoint to resume from.
        """
        run = self.active
        if self._trainer is not None and self._trainer.exitcode is None:
            raise FormError("the trainer is still running")
        if not RunDir(run.run_dir).checkpoint.exists():
            raise FormError(
                "the trainer stopped before its first checkpoint, so nothing can be resumed: start a new run"
            )
        self._job(self._start_trainer, dataclasses.replace(run.config, resume=True))

    def start_new_run(self, config: TrainConfig) -> None:
        """Stop the trainer and start `config` in its own run directory (in the job thread).

        Raises:
            FormError: The new run's directory cannot be locked (another process trains it, or it
                cannot be made); the current run goes on.
        """
        try:
            lock = claim_run(config.resolved_run_dir())
        except RunLockedError as error:
            raise FormError(str(error)) from None
        self._job(self._switch_run, config, lock)

    def _switch_run(self, config: TrainConfig, lock: RunLock) -> None:
        name = config.resolved_run_dir().name
        with self._lock:
            self._busy, old, trainer = f"Starting the run {plain(name)}…", self.active, self._trainer
            self._exit_seen = True  # stopped on purpose: not a death to record
        try:
            if trainer is not None:
                trainer.stop()
            run = old.store.get_run(old.run_id)
            if run is not None and run.status == "running":  # stopped here: `--resume` continues it
                old.store.set_run_status(old.run_id, "paused")
            with self._lock:
                previous, self._run_lock = self._run_lock, lock
            if previous is not None:
                previous.release()
            self._open(config)
            self._start_trainer(config)
        except Exception as error:
            log.exception("cannot start the run %s", name)
            self._problem = f"**Could not start {plain(name)}:** {plain(error)}"
        finally:
            with self._lock:
                self._busy = None

    def export(self, client: viser.ClientHandle, suffix: str, report: Callable[[str], None]) -> None:
        """Send the run's labelled pairs to `client` as a `suffix` file (in the job thread)."""
        self._job(self._export, self.active, client, suffix, report)

    def _job(self, work: Callable[..., object], *args: object) -> None:
        """Run `work(*args)` in the job thread; an error it did not expect is printed once with its
        traceback, where the future nobody reads would have swallowed it."""

        def run() -> None:
            try:
                work(*args)
            except Exception as error:
                self.problems.report(f"{getattr(work, '__name__', 'a job')} failed: {error!r}", error)

        self._jobs.submit(run)

    @staticmethod
    def _export(
        run: ActiveRun, client: viser.ClientHandle, suffix: str, report: Callable[[str], None]
    ) -> None:
        from rune.dataset import DatasetError, export_dataset

        path = Path(f"{run.run_id}{suffix}")
        try:
            with tempfile.TemporaryDirectory() as tmp:
                count = export_dataset(run.run_dir, Path(tmp) / path, run.run_id)
                client.send_file_download(path.name, (Path(tmp) / path).read_bytes(), save_immediately=True)
        except (DatasetError, StoreError, OSError) as error:  # OSError: no room for the file
            report(f"**No download:** {plain(error)}")
            return
        report(f"Downloaded {plain(path.name)}: {count} answered pairs.")

    # Tabs.

    async def _note_role(self, client: viser.ClientHandle) -> None:
        # Async, so viser runs it on the connection's own task, where the role is known.
        with self._lock:
            self._roles[client.client_id] = claim_tab(client)

    def _connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            role = self._roles.pop(client.client_id, "labeller")
        gui = client.gui
        gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        fit_page(client)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(MAIN_WIDTH)
        holder = f"{TAB_HOLDER}{client.client_id}-{secrets.token_hex(4)}"
        session = LabellingSession(
            lambda: self.active, holder, self.config.lease_seconds, self.clips, self.problems,
            on_label=self.read_now,
        )  # fmt: skip
        labelling = LabellingView(client, session)
        panel = gui.add_panel()
        with panel.add_tab("Progress", viser.Icon.CHART_LINE):
            progress = ProgressView(gui)
        controls = None
        if role == "operator":  # a labeller's tab never builds these widgets, so it cannot use them
            with panel.add_tab("Run", viser.Icon.SETTINGS):
                controls = ControlsView(client, self)
        panel.dock_right()
        panel.set_width(SIDE_WIDTH)
        tab = Tab(holder, role, labelling, progress, controls)
        with self._lock:
            # viser runs this and `_disconnect` on its thread pool: a tab closed while it was being
            # built may have been seen off already, and would otherwise stay here for good.
            gone = self.server is None or client.client_id not in self.server.get_clients()
            if not gone:
                self._tabs[client.client_id] = tab
        if gone:
            labelling.close()
            return
        tab.refresh(self.snapshot, self.trainer_status(), self.clips.eval_clip())
        # Reading localStorage waits for the browser's answer: not in this callback.
        threading.Thread(target=labelling.prefill_name, name="rune-prefill", daemon=True).start()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            tab = self._tabs.pop(client.client_id, None)
            self._roles.pop(client.client_id, None)
        if tab is not None:
            tab.labelling.close()

    def _clip_ready(self, query_id: int) -> None:
        with self._lock:
            tabs = list(self._tabs.values())
        for tab in tabs:
            tab.labelling.clip_ready(query_id)

    # The monitor.

    def read_now(self) -> None:
        """Have the monitor read the run and refresh every tab at once rather than at its next tick:
        a label just saved then counts in what each tab says (which pairs wait, when the next comes)."""
        self._read_now.set()

    def _monitor_loop(self) -> None:
        while True:
            self._read_now.wait(TICK_SECONDS)
            self._read_now.clear()
            if self._stopping.is_set():
                return
            try:
                self.tick()
            except StoreError as error:
                self.problems.report(str(error))
            except Exception as error:  # the monitor must outlive any one bad read
                self.problems.report(f"monitor tick failed: {error!r}", error)

    def tick(self) -> None:
        """Read the run, watch the trainer, refresh every tab."""
        with self._lock:
            run, reader = self.active, self._reader
        try:
            self.snapshot = reader.read()
        except StoreError as error:
            self.problems.report(str(error))
            return
        self._watch_trainer(run)
        trainer, robot = self.trainer_status(), self.clips.eval_clip()
        connected = self.server.get_clients() if self.server is not None else {}
        with self._lock:
            tabs = [tab for client_id, tab in self._tabs.items() if client_id in connected]
        for tab in tabs:
            try:
                tab.refresh(self.snapshot, trainer, robot)
            except StoreError as error:
                self.problems.report(str(error))
            except Exception as error:  # one tab's trouble must not stop the others' updates
                self.problems.report(f"refresh of a tab failed: {error!r}", error)

    def _watch_trainer(self, run: ActiveRun) -> None:
        """Record how the trainer ended, so the store tells the truth: the line it reported (which a
        full disk may have kept it from writing itself), or its exit if it died without a word."""
        with self._lock:
            trainer, seen = self._trainer, self._exit_seen
        if trainer is None or seen or (code := trainer.exitcode) is None:
            return
        with self._lock:
            self._exit_seen = True
        stored, error = run.store.get_run(run.run_id), trainer.error
        if code != 0 and stored is not None and stored.status != "finished":
            if error is not None and stored.last_error != error:
                run.store.set_error(run.run_id, error)
            elif error is None and stored.status != "failed":
                run.store.set_error(
                    run.run_id, f"the trainer process {describe_exit(code)} without reporting an error"
                )
        if error is not None:
            log.warning("the trainer stopped: %s", error)
        else:
            log.info("the trainer process %s", describe_exit(code))


def prepare(config: ServeConfig) -> ServeConfig:
    """Check `rune serve`'s options and settle the run: a new one, or the stored one to resume.

    Raises:
        FormError: Bad options, a run directory already in use without `--resume`, or nothing to
            resume.
    """
    if not 0 <= config.port <= 65535:
        raise FormError(f"--port must lie in 0..65535, got {config.port}")
    train = config.train
    run_dir = train.resolved_run_dir()
    if run_dir.exists() and not run_dir.is_dir():
        raise FormError(
            f"--run-dir {run_dir} is a file: pass a directory (the app keeps the run's store,"
            " checkpoints and clips in it)"
        )
    if train.resume:
        train = _stored_train(RunDir(run_dir))
    elif store_path(run_dir).exists():
        # Only a resumed run is written to (and so upgraded, if its store is older); otherwise
        # this only looks, and leaves the directory as it found it.
        with Store.open(run_dir, create=False) as store:
            if store.get_run(run_dir.name) is not None:
                raise FormError(
                    f"{run_dir} already holds a run: add --resume to continue it, or pass another --run-dir"
                )
    check_config(train)
    return dataclasses.replace(
        config, train=dataclasses.replace(train, run_dir=run_dir, resume=config.train.resume)
    )


def _stored_train(files: RunDir) -> TrainConfig:
    """The stored configuration of the run `rune serve --resume` continues.

    Raises:
        FormError: Nothing to resume, a store or stored configuration that cannot be read (the
            message names it), or a run that stopped before its first checkpoint.
    """
    try:
        stored = files.stored_run()
        if not files.checkpoint.exists():
            raise FormError(
                f"{files.path} holds a run that stopped before its first checkpoint, so it cannot be"
                " resumed: remove the directory to start over, or pass another --run-dir"
            )
        return config_from_stored(stored.config, files.path)
    except StoreError as error:
        raise FormError(str(error)) from None


def startup_lines(app: App) -> list[str]:
    """What `rune serve` prints once the app listens: both addresses, and a warning if it is exposed."""
    run = app.active
    teacher = "people in the browser" if run.human else f"the scripted teacher {run.config.teacher.name!r}"
    assert app.server is not None, "start the app first"
    warning = exposure_warning(app.config.host, app.server.get_port())
    return [
        f"{app.url}  (run {run.run_id} in {run.run_dir}, labelled by {teacher})",
        f"operator: {app.operator_url}  (also pauses, downloads and starts runs: keep it to yourself)",
        *([] if warning is None else [warning]),
        "Ctrl-C stops the app and its trainer; --resume continues the run later",
    ]


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C, and a service manager's or `kill`'s stop."""


def _interrupt(signum: int, frame: object) -> None:
    """The first stop signal stops the app; any later one while it stops only says so (a second
    Ctrl-C; GNU timeout signals the process and then its whole group), so that nothing cuts short
    the stop that returns leases, stops the trainer and releases the run's lock."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _already_stopping)
    raise KeyboardInterrupt


def _already_stopping(signum: int, frame: object) -> None:
    print("rune serve: already stopping (returning leases, saving the trainer's checkpoint)", file=sys.stderr)


def claim_run(run_dir: Path) -> RunLock:
    """`run_dir`'s lock, taken (the directory made if need be): a launch takes it before anything.

    Of two launches on one run, the second is refused here, before it reads the store, prints an
    address or starts a trainer; the first hands the lock to its trainer child.

    Raises:
        FormError: The path is a file, or the directory cannot be made.
        RunLockedError: Another live process trains the run; the message names that process.
    """
    if run_dir.exists() and not run_dir.is_dir():
        raise FormError(
            f"--run-dir {run_dir} is a file: pass a directory (the app keeps the run's store,"
            " checkpoints and clips in it)"
        )
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise FormError(f"cannot make --run-dir {run_dir}: {error.strerror or error}") from None
    lock = RunDir(run_dir).lock()
    lock.acquire()
    return lock


def _claim_and_prepare(config: ServeConfig) -> tuple[ServeConfig, RunLock]:
    """`prepare(config)` under the run's lock; a refused launch leaves no directory it made."""
    run_dir = config.train.resolved_run_dir()
    made = not run_dir.exists()
    lock = claim_run(run_dir)
    try:
        return prepare(config), lock
    except BaseException:
        if made:
            with contextlib.suppress(OSError):
                (run_dir / LOCK).unlink()
                run_dir.rmdir()
        lock.release()
        raise


def serve_main(config: ServeConfig) -> int:
    """`rune serve`: run the app until Ctrl-C; 2 with a one-line message on bad options."""
    # MuJoCo fixes its GL backend at its first import, and checking the task imports MetaWorld.
    select_backend()
    logging.basicConfig(level=logging.WARNING, format="rune serve: %(message)s")
    logging.getLogger("app").setLevel(logging.DEBUG if config.debug else logging.INFO)
    try:
        config, lock = _claim_and_prepare(config)
    except (FormError, StoreError, RunLockedError) as error:
        print(f"rune serve: {error}", file=sys.stderr)
        return 2
    # SIGTERM (a service manager, `kill`) stops the app as Ctrl-C does: the trainer child with it.
    handlers = {sig: signal.signal(sig, _interrupt) for sig in STOP_SIGNALS}
    app = App(config, functools.partial(SpawnedTrainer, debug=config.debug), lock=lock)
    try:
        app.start()
        for line in startup_lines(app):
            print(f"rune serve: {line}")
        if config.open_browser:
            webbrowser.open(app.operator_url)
        app.wait()
        if app.failure is not None:
            print("rune serve: stopping; continue this run with --resume once that is fixed", file=sys.stderr)
            return 1
    except KeyboardInterrupt:
        print("rune serve: stopping; continue this run with --resume", file=sys.stderr)
    except (StoreError, OSError) as error:
        print(f"rune serve: {error}", file=sys.stderr)
        return 1
    finally:
        for sig in STOP_SIGNALS:  # however it stops, nothing cuts the stop short
            signal.signal(sig, _already_stopping)
        try:
            app.stop()
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
    return 0
