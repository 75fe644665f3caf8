"""Errors meant for the user: the CLI prints their message, without a traceback."""


class ModemUserError(ValueError):
    """A bad input (task name, config value, file) with a message that says how to fix it."""


class SuiteNotInstalledError(ModemUserError):
    """The package behind a benchmark suite is missing."""


class Preempted(Exception):
    """A run stopped by a signal (modem.runner.PREEMPT_SIGNALS) right after a checkpoint:
    nothing is lost, and ``modem train resume=RUN_DIR`` continues it exactly."""

    def __init__(self, signum: int, step: int, run_dir: object) -> None:
        import signal

        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(
            f"stopped by {name} at step {step}, right after a checkpoint: continue it with "
            f"resume={run_dir}"
        )
